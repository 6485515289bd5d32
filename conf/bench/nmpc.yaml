# @package _global_
# NMPC control cycle on problems recorded from a closed loop (needs the model stage=train stores).
defaults:
  - override /terrain: stairs_up
  - override /controller: nmpc_fixed

bench:
  name: nmpc
  cycles: 150
  converged_iterations: 30     # sqp_converged: at most this many SQP iterations,
  converged_tol: 1.0e-8        # stopping once max |Δw| ≤ this
  ipopt_every: 10              # the ipopt reference solves every 10th problem (~0.1–1 s a solve)
  widths: [64, 128, 256]
