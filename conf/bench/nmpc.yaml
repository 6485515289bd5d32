# @package _global_
# NMPC control cycle on problems recorded from a closed loop (needs the model stage=train stores).
defaults:
  - override /terrain: stairs_up
  - override /controller: nmpc_fixed

bench:
  name: nmpc
  cycles: 150
  converged_iterations: 15
  widths: [64, 128, 256]
