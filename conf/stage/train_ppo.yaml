# The PPO baseline: train on the gym env within ppo.total_steps; checkpoints and learning curve.
name: train_ppo
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: train_ppo/s${seed}
tracked_groups: [sim, robot, terrain, ppo]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [timesteps, rollouts, 'ppo.ep_return_mean', 'ppo.success_rate', wall_train_s]   # metrics (fnmatch patterns) the summary shows first
