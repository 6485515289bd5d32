# @package _global_
# A grid over λ for one terrain (the fixed NMPC with each λ held): which λ a black-box search finds,
# the upper bound for language-guided adaptation. Minimises `sweep_objective` (physical penalty,
# + compare.failure_cost on failure); the summary lands in <sweep dir>/summary.{csv,md}.
#   python -m pipeline +experiment=sweep_grid terrain=stairs_down [hydra/launcher=local_parallel]
defaults:
  - override /stage: control
  - override /controller: nmpc_fixed

objective: sweep_objective
repeat: 100   # tuning episodes seeded apart from the comparison's (repeats 0–9): nothing is tuned on its seeds
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      controller.params.v_ref: 0.15,0.25,0.35
      controller.params.W_pitch: 8.0,15.0,30.0
      controller.params.du_max: 0.1,0.18
