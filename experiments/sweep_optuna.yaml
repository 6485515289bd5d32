# @package _global_
# Black-box search over λ for one terrain with Optuna (TPE, in-memory storage: the plugin's SQLite
# storage crashes with the SQLAlchemy MLflow needs). Minimises `sweep_objective`; bounds = the
# editable set's (conf/adapt). The best trial is in <sweep dir>/optimization_results.yaml.
#   python -m pipeline +experiment=sweep_optuna terrain=stairs_down hydra.sweeper.n_trials=30
defaults:
  - override /stage: control
  - override /controller: nmpc_fixed
  - override /hydra/sweeper: optuna

objective: sweep_objective
repeat: 100   # tuning episodes seeded apart from the comparison's (repeats 0–9): nothing is tuned on its seeds
hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lambda_${terrain.name}
    storage: null
    n_trials: 20
    n_jobs: 1
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${derived_seed:${seed},${terrain.name}}   # one sampler sequence per terrain, from the one seed
    params:
      controller.params.v_ref: interval(0.05, 0.45)
      controller.params.W_pitch: interval(1.0, 40.0)
      controller.params.W_z: interval(0.05, 5.0)
      controller.params.du_max: interval(0.05, 0.4)
      controller.params.alpha_sm: interval(0.3, 1.0)
