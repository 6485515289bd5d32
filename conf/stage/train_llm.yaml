# Fine-tune the small model for the choices task (llm=smollm2_ft: pipeline/adapt/finetune.py) into .models/llm/.
name: train_llm
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: train_llm/s${seed}
tracked_groups: [llm, adapt]   # config groups logged as MLflow params (the whole config is an artifact)
headline: [examples, steps, loss_first, loss_last, weights_sha256, wall_training_s]   # metrics (fnmatch patterns) the summary shows first
