# @package _global_
# Regulators side by side (report section): the comparison's adaptive episodes — every terrain × the same
# 10 paired repeats — with a real language model answering, SmolLM2-135M-Instruct behind a managed local
# server (conf/llm/smollm2.yaml). The rule-table episodes are the comparison's own nmpc_adaptive rows.
#   python -m pipeline +experiment=regulators [hydra/launcher=local_parallel] [llm.cache.mode=record]
# Recording a miss needs `make local-llm`; with the committed records it replays with the default install.
defaults:
  - override /stage: control

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      llm: smollm2        # in every job's overrides: the ledger's llm column, and how the report finds this sweep
      llm.server.args.n_threads: 1   # local_parallel's two workers start a server each: a thread apiece on 2 cores
      terrain: block,stairs_up,stairs_down
      controller: nmpc_adaptive
      repeat: range(10)

