# The operator-preference contrasts of the +experiment=preferences multiruns (preferences.json).
name: preferences
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: preferences
tracked_groups: [preferences]   # config groups logged as MLflow params (the whole config is an artifact)
headline: ['*.follows', '*.time_to_goal_s', '*.shock_physical']   # metrics (fnmatch patterns) the summary shows first
