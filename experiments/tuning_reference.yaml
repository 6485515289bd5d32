# @package _global_
# The geometric controller on nmpc_tuning's seeds (three terrains, repeats 200–209), the reference that
# +experiment=nmpc_tuning ranks its configurations against, in a sweep directory of its own:
#   python -m pipeline +experiment=tuning_reference hydra/launcher=local_parallel
defaults:
  - override /stage: control
  - override /controller: geometric

hydra:
  mode: MULTIRUN
  sweep:
    dir: ${paths.root}/multirun/tuning/reference
  sweeper:
    params:
      terrain: block,stairs_up,stairs_down
      repeat: range(200,210)
