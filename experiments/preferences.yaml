# @package _global_
# An operator preference in the closed loop (stage=preferences reads it): the adaptive NMPC on every terrain × the
# comparison's 10 paired repeats, under two opposite preferences added to every class instruction, for the rule
# table and the fine-tuned SmolLM2 (llm=smollm2_ft), both in the choices task; then the freeze-only controller,
# which asks no one:
#   python -m pipeline +experiment=preferences hydra/launcher=local_parallel [llm.cache.mode=record]
#   python -m pipeline +experiment=preferences hydra/launcher=local_parallel controller=nmpc_freeze_only llm=rules
#   python -m pipeline stage=preferences        (make preferences runs all three)
# The answers replay from cache/llm/ (committed with the ledger, whose "preferences" rows are these episodes);
# recording SmolLM2's needs make local-llm-train. llm.task is a sweep parameter so that every job's overrides
# (and so its ledger row, which `make verify` re-runs) carry it.
defaults:
  - override /stage: control
  - override /controller: nmpc_adaptive

hydra:
  mode: MULTIRUN
  sweep:
    dir: ${preferences.root}/${controller.name}
  sweeper:
    params:
      llm: rules,smollm2_ft
      llm.task: choices
      controller.guidance.preference: hurry,fragile
      terrain: block,stairs_up,stairs_down
      repeat: range(10)
