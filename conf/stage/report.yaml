# The report: every paper figure and number we reproduce, with its MLflow run and config hash.
name: report
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: report/s${seed}
tracked_groups: [report, compare]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [report_dir, ledger_rows, llm_records, 'aggregate.*']   # metrics (fnmatch patterns) the summary shows first
