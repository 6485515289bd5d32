# Table II from a stage=control multirun (compare.sweep_dir): penalties, aggregate, improvements, figures.
name: compare
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: compare/s${seed}
tracked_groups: [compare]   # config groups logged as MLflow params (the whole config is an artifact)
headline: ['aggregate.*', 'improvement_pct.*']   # metrics (fnmatch patterns) the summary shows first
