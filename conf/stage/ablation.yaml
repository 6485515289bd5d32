# Loss ablation of the neural kinematics (ablation/ for types, seeds, horizon).
name: ablation
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: ablation/s${seed}
tracked_groups: [data, model, ablation]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [test_windows, test_episodes, 'rmse_x_step10_type?', 'rmse_x_step10_type3-*', rmse_x_step10_kinematic, 'rmse_pitch_step10_type?']   # metrics (fnmatch patterns) the summary shows first
