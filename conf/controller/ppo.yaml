# The PPO baseline's policy as a controller (pipeline/baselines/ppo.py); stage=train_ppo trains it.
name: ppo
tracked_groups: [ppo]   # the config groups it reads, logged as MLflow params with the stage's
checkpoint: null            # a ppo.zip; null: the policy store entry of this config (stage=train_ppo)
trust_checkpoint: false     # a checkpoint outside ppo.store loads only when true: loading a ppo.zip runs its pickles
deterministic: true         # the policy's mean action
