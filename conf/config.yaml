# Primary config. Groups mirror pipeline/ modules; paper presets are `+experiment=<name>` (experiments/).
defaults:
  - sim: default
  - robot: nubot
  - terrain: stairs_up
  - model: residual_mlp
  - controller: nmpc_adaptive  # the paper's method; it and nmpc_fixed need the model stage=train stores
  - llm: rules
  - tracking: local
  - bench: startup
  - imu: default
  - data: default
  - ablation: default
  - adapt: default
  - compare: default
  - preferences: default
  - ppo: default
  - report: default
  - generalize: default
  - verify: default
  - stage: all              # last: a stage preset may override the groups above
  - override hydra/help: lgnmpc
  - _self_

# The one seed: every RNG of a job is seeded from it (pipeline.seeding).
seed: 0
# An episode's repeat index: stage=control seeds its episode with seed + repeat, so repeats vary
# sensor noise and start pose while the model and data (keyed by seed) stay the same.
repeat: 0
# The metric the job returns to a sweeper (Optuna minimises it); null: none.
objective: null
# What a job needs from the stores (the dataset, the model, the PPO policy) and lacks is built from its
# config first, once per multirun (pipeline.stages.build_missing); false: refuse, naming the commands.
stores:
  build_missing: true

paths:
  root: ${work_root:}
  # Read-only material laid beside the checkout (paper, notes, real IMU logs).
  shared: ${oc.env:PIPELINE_SHARED,${paths.root}/../shared}

hydra:
  job:
    name: ${stage.name}
    chdir: false
  run:
    dir: ${paths.root}/outputs/${stage.name}/${now:%Y-%m-%d_%H-%M-%S_%f}
  sweep:
    dir: ${paths.root}/multirun/${stage.name}/${now:%Y-%m-%d_%H-%M-%S_%f}
    subdir: ${hydra.job.num}
  callbacks:
    mlflow_parent_run:
      _target_: pipeline.tracking.callbacks.MlflowMultirunCallback
