"""Real-log IMU analysis (paper Sec. V-F, Fig. 8): readers, time-base checks, residual and speed."""
