# The main job: every implemented stage, in dependency order (data → model → control → report).
name: all
stages: [datagen, train, ablation, control, imu]
