# The PPO baseline: train on the gym env within ppo.total_steps; checkpoints and learning curve.
name: train_ppo
