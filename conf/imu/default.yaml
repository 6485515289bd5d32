# Real-log IMU residual analysis (stage=imu). Default log: BorealTC Husky on snow (hard impacts).
log: ${paths.shared}/data/imu/borealtc/SNOW/imu_20.csv
format: auto            # auto | csv | rosbag | ouster_pcap | sim
max_log_mb: 2048        # a larger log file is refused before reading (readers hold it in memory several times)
reference: auto         # auto (pro_<id>.csv beside imu_<id>.csv, bag odometry, sim speed) | none | CSV path
metadata: null          # Ouster sensor metadata JSON; null: the .json beside the pcap
topic: null             # sensor_msgs/Imu topic of a bag; null: the only one
odom_topic: null        # nav_msgs/Odometry topic for the reference speed; null: the only one, if any
columns: null           # CSV mapping when detection is not enough: {time: .., ax: .., ay: .., az: .., wx: .., wy: .., wz: ..}
units: {time: auto, accel: auto, gyro: auto}   # auto reads the header; else s|ms|us|ns, m/s^2|g, rad/s|deg/s
timebase: {gap_factor: 10.0, burst_ratio: 0.5}
g0: 9.80665
smoothing_window_s: 0.5
impact: {threshold_g: 0.25, min_separation_s: 0.5}
ahrs: {gain: 0.5, acceleration_rejection_deg: 10.0}
speed:
  zupt_window_s: 0.3        # at rest: std ‖a‖ < zupt_accel_std_g·g₀ and mean ‖ω‖ < zupt_gyro_dps over the window
  zupt_accel_std_g: 0.02
  zupt_gyro_dps: 2.0
  bias_alpha: 0.05          # at-rest bias tracking (exponential average per sample)
  leak_tau_s: 2.0           # velocity high-pass time constant (drift bound); .inf disables
  shock_reject_g: 2.0       # samples with |‖a‖/g₀ − 1| above this are not integrated (velocity held)
