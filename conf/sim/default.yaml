# PyBullet world, sensing front end and episode rules (Sec. III-A/B, V-A).
physics_hz: 100            # 1/100 s steps (1/60 fails to climb); commands held for control_dt
control_dt: 0.1            # u = [v, ω_f, ω_r] at 10 Hz
solver_iterations: 25      # 20 stalls on 0.20/0.28 stairs; 50 costs 1.4× the step time
solver_residual_threshold: 1.0e-7  # the solver stops iterating once the residual is below this
timeout_s: 60.0            # the paper's success criterion: goal within 60 s without tipping
tipover_deg: 80.0          # |roll| or |pitch| ≥ this ends the episode as tipped over
impact_impulse: 0.5        # a control step with more chassis–terrain contact impulse (N·s) is an impact
start_z_clearance: 0.01    # spawn height above the ground under the tracks (m)
start_jitter: {x: 0.02, yaw_deg: 1.0}   # uniform ± around the terrain's start pose, from the seed
start_rpy_deg: [0.0, 0.0, 0.0]          # extra initial roll, pitch (nose-up), yaw
lidar:
  mount: [0.0, 0.0, 0.30]  # sensor origin in the chassis frame (m)
  azimuths_deg: [0]        # one sagittal fan ahead and one behind (the paper's model is planar);
                           # each extra fan costs ~4 % of the real-time factor
  rays_per_fan: 40
  ground_range: [0.05, 2.4] # level-ground hit distances the beams are spread over (m)
  nominal_height: 0.42     # sensor height above level ground, for the beam pattern (m)
  range: 5.0
  noise_std: 0.005         # range noise (m)
heightmap:
  # prior: ExtractHeightMap(P) of a survey cloud of the whole course before the run (Alg. 1, offline);
  # scan: the robot's own lidar scans accumulated online (occluded cells filled from their neighbours).
  source: prior
  resolution: 0.0625       # cell size (m), ≤ d_m
  half_width: 0.5          # lateral extent around the course centre line (m)
sensing:
  n_m: 32                  # M_t has 2 n_m + 1 = 65 samples (≈ the paper's 64 bins)
  d_m: 0.0625
  history: 4               # k, length of the history buffer B_t
imu:
  accel_noise_std: 0.05    # m/s², white, per sample
  gyro_noise_std: 0.005    # rad/s
  lowpass_hz: 15.0         # first-order low-pass (raw contact spikes reach tens of m/s²)
