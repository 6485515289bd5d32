# @package _global_
# One-at-a-time sensitivity of candidate ascend edits (the evidence behind conf/llm/rules.yaml): the
# fixed NMPC with λ_0 plus one edit (or a flipper pair's) from the start, against λ_0 itself ([]), on
# stairs up, 10 repeats seeded apart from the comparison's (repeats 100–109), paired by repeat. The
# table (paired-bootstrap intervals) lands in <sweep dir>/sensitivity/; `make sensitivity` runs both classes.
defaults:
  - override /stage: control
  - override /controller: nmpc_oracle
  - override /terrain: stairs_up

controller:
  oracle_class: ascend
  # the candidate edits (the ascend rule's before this sensitivity revised it), each probed alone
  oracle_edits: {v_ref: 0.25, W_pitch: 20.0, W_front: 8.0, W_rear: 8.0, Kp_front: 2.5, Kp_rear: 2.5}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      controller.oracle_keys: "[],[v_ref],[W_pitch],[W_front,W_rear],[Kp_front,Kp_rear]"
      repeat: range(100,110)
  callbacks:
    sensitivity:
      _target_: pipeline.stages.compare.SensitivityCallback
