# Real-log IMU residual analysis; parameters in the `imu` group.
name: imu
