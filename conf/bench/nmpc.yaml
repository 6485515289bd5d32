# @package _global_
# NMPC control cycle on problems recorded from a closed loop (needs the model stage=train stores).
defaults:
  - override /terrain: stairs_up
  - override /controller: nmpc_fixed

bench:
  name: nmpc
  cycles: 150
  converged_iterations: 50     # sqp_converged (line search): at most this many SQP iterations,
  converged_tol: 1.0e-9        # stopping once max |Δw| ≤ this
  converged_halvings: 10       # line search down to α = 2^-10
  ipopt_every: 25              # the ipopt reference solves every 25th problem (~1–10 s a solve)
  widths: [64, 128, 256]
  closed_loop:                 # whole episodes, fast path vs converged SQP (the closed-loop cost gap)
    terrains: [block, stairs_up, stairs_down]
    repeats: 24                # episode seeds seed, …, seed + 23 (single episodes are chaotic)
    max_cycles: 400
