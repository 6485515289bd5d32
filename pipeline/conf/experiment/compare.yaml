# @package _global_
# The paper's comparison (Sec. V-D): terrains × controllers × 3 repeats (`repeat` varies sensor noise
# and the start pose) as one multirun under a parent MLflow run; at its end the Table II analogue is
# written to <sweep dir>/comparison/ and logged on the parent.
#   python -m pipeline +experiment=compare [hydra/launcher=local_parallel]
defaults:
  - override /stage: control

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      terrain: block,stairs_up,stairs_down
      controller: nmpc_adaptive,nmpc_fixed,ppo,geometric
      repeat: 0,1,2
  callbacks:
    comparison:
      _target_: pipeline.stages.compare.ComparisonCallback
