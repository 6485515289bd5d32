# @package _global_
# CI scale: every stage shrunk so the whole chain runs in minutes on 2 cores. Tests and CI use it.
bench:
  repeats: 2
  compose_repeats: 3
sim:
  timeout_s: 20.0   # not the paper's 60 s: an episode that cannot climb at this scale stops sooner
data:
  samples: 1200
model:
  train:
    max_epochs: 400
    patience: 60
ablation:
  seeds: [0, 1]
  leave_one_out: [over]
  flippers: [kinematic]
  test:
    samples: 300
  bootstrap:
    resamples: 200
ppo:
  total_steps: 2048
  n_steps: 256
  batch_size: 128
  checkpoint_every: 1024
  evaluation:
    episodes: 1
tracking:
  mlflow:
    local_dir: ${paths.root}/.mlflow/smoke  # a database of its own: the paper report never finds a smoke run, nor the reverse
report:
  dir: ${paths.root}/outputs/report_smoke   # the committed reports/ come from the full chain only
  llm_records: ${report.dir}/llm            # its LLM records beside it (`make golden` copies both to tests/golden/)
preferences:
  root: ${paths.root}/outputs/preferences_smoke   # the chain's one preference episode (make golden's), apart from the paper's
