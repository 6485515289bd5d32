# Geometric flipper baseline / data-collection driver (pipeline/control/geometric.py): the flipper
# rules' targets tracked by a P-law, at a fixed speed.
defaults:
  - /flipper_rules@rules: geometric
  - _self_

name: geometric
tracked_groups: []   # the config groups it reads, logged as MLflow params with the stage's
v_ref: 0.30              # the paper's speed target (m/s)
kp: 2.0                  # P-law on flipper rates (1/s)
