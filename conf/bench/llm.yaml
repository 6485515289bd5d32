# @package _global_
# The local language model on real prompts (the committed records' contexts) in each template, with and
# without the JSON Schema: valid-answer rate, prompt tokens, latency, prefill and decode tokens/s; beside
# a cache hit and their ratio. Needs `make local-llm` (`make bench-llm` copies metrics.json into reports/).
defaults:
  - override /controller: nmpc_adaptive
  - override /llm: smollm2

bench:
  name: llm
  contexts: 6              # prompts per template and schema setting, round robin over terrain class
  hit_repeats: 200
  records: ${llm.cache.records}
