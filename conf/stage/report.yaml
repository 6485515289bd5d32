# The report: every paper figure and number we reproduce, with its MLflow run and config hash.
name: report
