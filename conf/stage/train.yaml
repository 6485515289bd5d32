# Fit the neural kinematics on the dataset of this config (model/ for architecture, loss, training).
name: train
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: train/s${seed}
tracked_groups: [sim, robot, data, model]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [epochs, best_val_fit, val_score, val_rmse_x_step10, val_rmse_pitch_step10, model_hash, wall_training_s]   # metrics (fnmatch patterns) the summary shows first
