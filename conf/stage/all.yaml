# The main job: every implemented stage, in dependency order (data → model → control → report).
name: all
# The comparison is a multirun (+experiment=compare) and the report reads every result: `make run` runs
# this, then those two.
stages: [datagen, train, ablation, train_ppo, generalize, imu]
