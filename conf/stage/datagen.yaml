# Perturbed geometric-controller episodes → the kinematics dataset (parameters in data/).
name: datagen
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: datagen/s${seed}
tracked_groups: [sim, robot, data]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [samples, episodes, validation_samples, dataset_hash, wall_generation_s]   # metrics (fnmatch patterns) the summary shows first
