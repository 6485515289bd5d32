# The PPO baseline's policy as a controller (pipeline/baselines/ppo.py); stage=train_ppo trains it.
name: ppo
tracked_groups: [ppo]   # the config groups it reads, logged as MLflow params with the stage's
checkpoint: null            # a ppo.zip; null: the policy store entry of this config (stage=train_ppo)
deterministic: true         # the policy's mean action
