# Loss ablation (Sec. V-C): Types 1–3, Type 3 without each of leave_one_out and with each flipper mode, × seeds, window protocol
# with H = 10, scored on test episodes generated apart from the training/validation dataset.
types: [1, 2, 3]
leave_one_out: [over, mag, reg]   # Type 3 without L_over / L_mag / L_reg (Type 2 is Type 3 without L_sm)
flippers: [kinematic, residual]   # model.loss_type with each of these model.flippers (pipeline/kinematics/flippers.py)
seeds: [0, 1, 2]
horizon: 10
test:
  samples: 1500          # ≥ 100 windows of H = 10 (the test seed is derived from `seed`)
bootstrap:
  resamples: 2000        # over test windows, for the 90 % intervals
workers: 2               # training processes, one torch thread each
