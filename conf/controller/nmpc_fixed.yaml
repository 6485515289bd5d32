# Constrained neural MPC (Sec. III-C) with the paper's default parameters (Sec. V-A), λ held fixed.
defaults:
  - /flipper_rules@flipper_reference: geometric   # flipper reference angles: the geometric rules on M_t (see nmpc.py)
  - _self_

name: nmpc_fixed
kind: nmpc_fixed  # which controller make_controller builds (name: the method's label)
tracked_groups: [model]   # the config groups it reads, logged as MLflow params with the stage's
horizon: 12                 # H
params:                     # λ: every entry is a run-time solver parameter (Table III); the paper's defaults
                            # (Sec. V-A) but v_max, chosen with v0 and model.flippers on tuning seeds 200–209
                            # against the geometric controller (+experiment=nmpc_tuning; reports/tuning/)
  W_fwd: 3.0
  W_z: 0.5
  W_pitch: 15.0
  W_front: 5.0
  W_rear: 5.0
  R_v: 1.0e-3
  R_front: 2.0e-2
  R_rear: 2.0e-2
  Kp_front: 2.0
  Kd_front: 0.3
  Kp_rear: 2.0
  Kd_rear: 0.3
  du_max: 0.18              # Δu_max: the speed channel's change per control step (m/s)
  alpha_sm: 0.8
  v_ref: 0.30
  v_min: 0.0
  v_max: 0.35              # the paper's 0.5 let the plan chase the x reference past v_ref at the edges
v0: 0.30                    # the command before the first cycle and the floor of eq. 14's ramp (m/s); the
                            # paper's 0.12 left the plan's first move too small to leave a step face; as a floor
                            # it also holds an edited v_ref below it at min(v0, v_max)
flipper_du_max: 0.18        # the flipper channels' change per control step (rad/s): λ_0's Δu_max, not edited
terminal_scale: 1.0         # W_e = terminal_scale · W
plan_rate_limit: false      # true: the plan obeys the applied control's rate limit too, |u_j − u_{j−1}| ≤ Δu_max
                            # (the flippers' flipper_du_max) from the last command, as QP rows; the paper limits
                            # only the applied control (pipeline/control/sqp.py)
state_bounds:               # s_lb ≤ ŝ ≤ s_ub on [x, z, θ_p, θ_f, θ_r]; x, z unbounded (no QP rows)
  lower: [-.inf, -.inf, -1.2, -1.0472, -1.0472]
  upper: [.inf, .inf, 1.2, 1.0472, 1.0472]
solver:
  rti_iterations: 3         # SQP iterations per cycle (1: the classic real-time iteration; 50 with step_tol=1e-9: converged SQP)
  step_tol: 0.0             # stop iterating once max |Δw| ≤ this (0: always rti_iterations)
  halvings: 10              # line search: α ∈ {1, ½, …, 2^-10}, the first that lowers the ℓ1 merit (0: full steps)
  merit_penalty: 100.0      # ρ of the merit cost + ρ‖d‖₁ (above the gap multipliers)
  qp: daqp                  # CasADi conic plugin for the condensed QP: daqp | qrqp | qpoases | osqp
  model: compiled           # f_θ's linearisation: compiled (generated C, gcc) | casadi (CasADi's VM) | l4casadi (optional)
  march: native             # the compiled model's target (gcc -march): native, x86-64-v3, … — the same bits on every one
  build_dir: ${paths.root}/.build/nmpc  # compiled models, one shared library per weights/horizon/flags/CPU
  deadline_ms: 50.0         # a slower solve is counted (wall_deadline_overruns); only in real-time mode is it failed
  realtime: false           # true: a solve past deadline_ms counts as failed (shifted plan, then safe stop) — the
                            # trajectory then depends on the machine's speed; off for every reproducible run
