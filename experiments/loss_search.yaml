# @package _global_
# The loss weights of Table I (λ_over, λ_sm, λ_mag, δ), chosen on the validation episodes: an Optuna (TPE)
# search in which each trial trains a Type-3 model (stage=train, early-stopped on validation) and scores
# it by `val_score` (the step-H open-loop error on the validation windows, `horizon_score`). The test
# episodes of the ablation never enter. The chosen weights are recorded in conf/model/residual_mlp.yaml.
#   python -m pipeline +experiment=loss_search            (two trials at a time, one torch thread each)
defaults:
  - override /stage: train
  - override /hydra/sweeper: optuna
  - override /hydra/launcher: local_parallel

objective: val_score
model:
  train:
    threads: 1
hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: loss_weights
    storage: null
    n_trials: 8
    n_jobs: 2
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${derived_seed:${seed},loss_weights}
      n_startup_trials: 4
    params:
      model.loss.over: tag(log, interval(0.03, 3.0))
      model.loss.sm: tag(log, interval(0.03, 3.0))
      model.loss.mag: tag(log, interval(1.0e-4, 0.1))
      model.loss.delta: interval(1.0, 5.0)
