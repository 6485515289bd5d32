# The main job: every implemented stage, in dependency order (data → model → control → report).
name: all
# The comparison is a multirun (+experiment=compare) and the report reads every result: `make run` runs
# this, then those two.
stages: [datagen, train, ablation, train_ppo, generalize, imu]
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: all/s${seed}
tracked_groups: []   # config groups logged as MLflow params (the whole config is an artifact)
headline: ['*.epochs', '*.best_val_fit', '*.heights_passed', 'ablation.test_windows']   # metrics (fnmatch patterns) the summary shows first
