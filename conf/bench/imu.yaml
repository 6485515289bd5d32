# A 1-hour, 100 Hz log (the `imu.log` repeated) through read + time base + analysis; target ≤ 10 s.
name: imu
hours: 1.0
rate_hz: 100.0
target_s: 10.0
