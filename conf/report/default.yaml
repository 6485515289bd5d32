# stage=report: collects the latest finished ablation, compare, generalize, train_ppo and imu outputs
# (found through MLflow) into `dir`. The paper's own numbers, shown beside ours where it gives them:
dir: ${paths.root}/reports
force: false              # true: write even when the store gives fewer ledger rows than dir/runs.csv holds
paper:
  table_ii:                 # Table II (paper normalisation): [Stability, Swing, Shock]
    block:
      nmpc_adaptive: [0.39, 0.63, 1.40e-4]
      nmpc_fixed: [0.50, 0.33, 3.04e-3]
      ppo: [0.50, 0.50, 1.00]
    stairs_up:
      nmpc_adaptive: [0.37, 0.08, 2.96e-4]
      nmpc_fixed: [0.66, 0.00, 0.00]
      ppo: [0.50, 1.00, 1.00]
    stairs_down:
      nmpc_adaptive: [0.49, 0.12, 0.00]
      nmpc_fixed: [0.56, 0.98, 0.57]
      ppo: [0.50, 0.50, 0.76]
  improvement_pct:          # Sec. V-D: adaptive NMPC's aggregate improvement over …
    nmpc_fixed: 42
    ppo: 67
  ablation: "Type 3 (full loss) gives the most accurate and stable rollouts for every component"
  generalize: "feasible configurations and bounded pitch at every height, no retraining"
  ftr_bench:                # the PPO baseline's source (FTR-Bench, Isaac Sim)
    steps: millions
    network: 512x512x512
    simulator: Isaac Sim, GPU
# Where the LLM cache records of the ledger's episodes go, beside the report: the report stage exports
# exactly those from the local cache and deletes every other record there. For reports/ that is the
# committed cache/llm/; a report written elsewhere (report.dir=…) keeps its records beside it too.
llm_records: ${report.dir}/../cache/llm
# The loss-weight search behind conf/model/residual_mlp.yaml's weights: the summary.csv of a
# `+experiment=loss_search` multirun, committed (the search is not part of `make run`).
loss_search: ${paths.root}/reports/loss_search.csv
# The one-at-a-time sensitivity behind conf/llm/rules.yaml: the sensitivity.json of each
# `+experiment=sensitivity_<class>` multirun, committed by `make sensitivity` (not part of `make run`).
sensitivity: ${paths.root}/reports/sensitivity
# The tuning behind the fixed NMPC's configuration (controller.v0, λ_0's v_max, model.flippers): the
# tuning.json of a `+experiment=nmpc_tuning` multirun on seeds 200–209, committed (not part of `make run`).
tuning: ${paths.root}/reports/tuning/nmpc.json
# "Regulators side by side": the adaptive NMPC's episodes under other regulators (llm config groups),
# each from the newest `+experiment=regulators` multirun and `stage=generalize` run of that group, beside
# the rule table's (the comparison's). The cache-hit latency beside theirs: `stage=bench bench=llm`'s
# metrics.json, committed (`make bench-llm`).
regulators: [smollm2, smollm2_ft]
bench_llm: ${paths.root}/reports/bench_llm.json
llm_eval: ${paths.root}/reports/llm_eval.json   # make llm-eval: the choices task on the labelled set
preferences: ${paths.root}/reports/preferences.json   # make preferences: an operator preference in the closed loop
