# One episode on the generalisation course (generalize.course), per-height results and Fig. 7.
name: generalize
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: generalize/${controller.name}/s${seed}
tracked_groups: [sim, robot, controller, compare, generalize]   # config groups logged as MLflow params, with the controller's own
headline: [heights_passed, '*.passed']   # metrics (fnmatch patterns) the summary shows first
