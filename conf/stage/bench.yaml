# Benchmarks: `stage=bench bench=<name>` prints a table and writes metrics.json.
name: bench
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: bench/${bench.name}
tracked_groups: [bench]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [bench, '*median*']   # metrics (fnmatch patterns) the summary shows first
