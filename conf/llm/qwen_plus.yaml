# DashScope Qwen-Plus (the paper's LLM). The key comes from the environment only.
provider: dashscope
model: qwen-plus
api_key_env: DASHSCOPE_API_KEY
temperature: 0.0
seed: 0
cache:
  mode: replay
  dir: ${paths.root}/cache
