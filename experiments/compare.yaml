# @package _global_
# The paper's comparison (Sec. V-D): terrains × controllers × 10 repeats (`repeat` varies sensor noise
# and the start pose; repeat r of every controller shares its seed: the pairs) as one multirun under a
# parent MLflow run; at its end the Table II analogue with paired-bootstrap intervals is written to
# <sweep dir>/comparison/ and logged on the parent. Beside the paper's three methods and the geometric
# baseline, the attribution rows: nmpc_freeze_only (instructions and freezes, no edits) and
# nmpc_oracle_{ascend,descend} (a class's λ from the start, no switching).
#   python -m pipeline +experiment=compare [hydra/launcher=local_parallel]
defaults:
  - override /stage: control

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      terrain: block,stairs_up,stairs_down
      controller: nmpc_adaptive,nmpc_fixed,ppo,geometric,nmpc_freeze_only,nmpc_oracle_ascend,nmpc_oracle_descend
      repeat: range(10)
  callbacks:
    comparison:
      _target_: pipeline.stages.compare.ComparisonCallback
