# @package _global_
# Choosing the fixed NMPC's configuration on tuning seeds: the fixed NMPC on the three terrains,
# repeats 200–209 — apart from the comparison's (0–9), the power experiment's (10–39) and the
# sensitivity's (100–109) — for each model.flippers mode (pipeline/kinematics/flippers.py) and whatever
# else the command line sweeps, against the geometric controller on the same seeds. At the end every
# configuration's paired gap, geometric minus it (pipeline/metrics/breakdown.py), lands ranked in
# <sweep dir>/tuning/{tuning.md,tuning.json}. The reference first:
#   python -m pipeline +experiment=tuning_reference hydra/launcher=local_parallel
#   python -m pipeline +experiment=nmpc_tuning hydra/launcher=local_parallel [controller.params.R_v=0.001,0.1 ...]
defaults:
  - override /stage: control
  - override /controller: nmpc_fixed

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      terrain: block,stairs_up,stairs_down
      model.flippers: learned,kinematic,residual
      repeat: range(200,210)
  callbacks:
    tuning:
      _target_: pipeline.stages.compare.TuningCallback
      reference_sweep: ${paths.root}/multirun/tuning/reference
