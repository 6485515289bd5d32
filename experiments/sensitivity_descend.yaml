# @package _global_
# One-at-a-time sensitivity of candidate descend edits (the evidence behind conf/llm/rules.yaml): the
# fixed NMPC with λ_0 plus one edit (or a flipper pair's) from the start, against λ_0 itself ([]), on
# stairs down, 10 repeats seeded apart from the comparison's (repeats 100–109), paired by repeat. The
# table (paired-bootstrap intervals) lands in <sweep dir>/sensitivity/; `make sensitivity` runs both classes.
defaults:
  - override /stage: control
  - override /controller: nmpc_oracle
  - override /terrain: stairs_down

controller:
  oracle_class: descend
  # the candidate edits (the descend rule's before this sensitivity revised it), each probed alone
  oracle_edits: {v_ref: 0.15, v_max: 0.25, W_pitch: 25.0, W_z: 1.0, R_v: 0.01, du_max: 0.10, alpha_sm: 0.6,
                 Kp_front: 2.5, Kp_rear: 2.5}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      controller.oracle_keys: "[],[v_ref,v_max],[W_pitch],[W_z],[R_v],[du_max],[alpha_sm],[Kp_front,Kp_rear]"
      repeat: range(100,110)
  callbacks:
    sensitivity:
      _target_: pipeline.stages.compare.SensitivityCallback
