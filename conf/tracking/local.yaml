mlflow:
  # null: embedded SQLite database in local_dir (git-ignored); or a server, e.g. http://mlflow:5000
  uri: null
  local_dir: ${paths.root}/.mlflow
  experiment: lgnmpc
rerun:
  app_id: lgnmpc
