# Offline, deterministic regulator (not an LLM): the default until a recorded LLM cache exists.
provider: rules
model: rules-v1
cache:
  mode: replay
  dir: ${paths.root}/cache
