# @package _global_
# The LLM cache on realistic prompts: record (miss) through the rule-based client, then hits;
# the regulator's whole update on a hit; import of the committed text form. Target: hit ≤ 1 ms median.
defaults:
  - override /controller: nmpc_adaptive
  - override /llm: rules

bench:
  name: cache
  entries: 200
  hit_repeats: 5
  target_hit_ms: 1.0
