# Joblib (loky processes) with one worker per core of a 2-core machine; `-m hydra/launcher=local_parallel`.
# The plugin's own `hydra/launcher=joblib` uses every core.
defaults:
  - joblib

n_jobs: 2
