# @package _global_
# Regulators side by side with the fine-tuned SmolLM2 (conf/llm/smollm2_ft.yaml: the choices task, in-process)
# answering: the episodes of +experiment=regulators, every terrain × the comparison's 10 paired repeats.
#   python -m pipeline +experiment=regulators_ft [hydra/launcher=local_parallel] [llm.cache.mode=record]
# Recording a miss needs `make local-llm local-llm-train`; with the committed records it replays with the
# default install.
defaults:
  - override /stage: control

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      llm: smollm2_ft     # in every job's overrides: the ledger's llm column, and how the report finds this sweep
      terrain: block,stairs_up,stairs_down
      controller: nmpc_adaptive
      repeat: range(10)
