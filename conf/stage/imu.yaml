# Real-log IMU residual analysis; parameters in the `imu` group.
name: imu
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: imu/${imu.format}
tracked_groups: [imu]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [log, samples, rate_hz, duration_s]   # metrics (fnmatch patterns) the summary shows first
