# @package _global_
# The choices task scored offline on a labelled set (pipeline/bench/llm_eval.py): every answerer on every item,
# with its instruction, a shuffled one and a content-free one, through the cache in cache/llm_eval/ (committed).
# The job's llm.cache sets the mode and store: replay by default; llm.cache.mode=record records what is missing (SmolLM2 needs `make local-llm`).
# `make llm-eval` copies the result into reports/llm_eval.json.
defaults:
  - override /controller: nmpc_adaptive

bench:
  name: llm_eval
  set: ${paths.root}/data/llm/eval_set.jsonl   # any labelled file of the same format (pipeline/adapt/labelled.py)
  records: ${paths.root}/cache/llm_eval
  content_free: "N/A"      # the content-free instruction ("Calibrate Before Use", arXiv 2102.09690)
  answerers:               # name: {llm: a conf/llm file, overrides: merged into it}; the task is always choices
    rules: {llm: rules}
    smollm2_generate_0shot: {llm: smollm2, overrides: {shots: 0, sampling: {max_tokens: 100}}}
    smollm2_generate_4shot: {llm: smollm2, overrides: {shots: 4, sampling: {max_tokens: 100}}}
    smollm2_score_0shot: {llm: smollm2, overrides: {shots: 0, decode: score}}   # each candidate's log-likelihood
    smollm2_score_0shot_calibrated: {llm: smollm2, overrides: {shots: 0, decode: score, calibrate: "N/A"}}
    smollm2_score_4shot: {llm: smollm2, overrides: {shots: 4, decode: score}}
    smollm2_score_4shot_calibrated: {llm: smollm2, overrides: {shots: 4, decode: score, calibrate: "N/A"}}
    smollm2_ft: {llm: smollm2_ft}   # trained for the task (stage=train_llm llm=smollm2_ft), answering in-process
