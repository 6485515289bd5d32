# Re-run the rows of a ledger (verify.ledger) offline in strict replay; every deterministic metric must be identical.
name: verify
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: verify
tracked_groups: [verify]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [rows_checked, rows_identical, rows_differing, cache_misses]   # metrics (fnmatch patterns) the summary shows first
