# Comparative experiment (Sec. V-D, Table II, eq. 20). `+experiment=compare` runs the episodes as one
# multirun and tabulates them at its end; `stage=compare` tabulates an existing stage=control multirun.
sweep_dir: null             # a stage=control multirun folder; null: the latest under multirun/control/
scales:                     # the method-independent normalisation: each indicator / its reference scale
  max_abs_roll: 0.35        # rad (20°)
  max_abs_pitch: 0.79       # rad (45°)
  max_abs_roll_rate: 1.0    # rad/s
  max_abs_pitch_rate: 2.0   # rad/s
  max_abs_ax: 20.0          # m/s² (≈ 2 g)
  max_abs_az: 20.0          # m/s²
paper_methods: [nmpc_adaptive, nmpc_fixed, ppo]   # the paper normalisation's min–max ranges over these only
bootstrap:
  resamples: 2000           # paired bootstrap over (terrain, repeat) pairs: the 90 % intervals
event_window_s: 1.0         # the event-aligned view: indicators within ± this of each instruction (s)
failure_cost: 10.0          # added to a run's physical penalty when it fails (sweep_objective, λ sweeps)
