# DashScope Qwen-Plus (the paper's LLM) through the dashscope SDK. The key comes from the environment
# only (the variable named here); replay needs none. Record real answers with
#   DASHSCOPE_API_KEY=… python -m pipeline … llm=qwen_plus llm.cache.mode=record
provider: dashscope
model: qwen-plus
task: edit               # edit: numeric edits of λ (the paper's); choices: a word per parameter group (adapt.choices)
shots: 0                 # choices only: worked examples before the question, in order from `exemplars`
exemplars: ${paths.root}/data/llm/exemplars.jsonl
api_key_env: DASHSCOPE_API_KEY
base_url: null           # null: the SDK's endpoint; a test points it at a fake server on 127.0.0.1
sampling:                # allow-listed: every entry reaches the provider and the cache key
  temperature: 0.0
  seed: 0
  response_format: {type: json_object}
timeout_s: 20.0          # per attempt
max_retries: 3           # on 429, 5xx, timeouts and dropped connections, with exponential backoff
backoff_s: 0.5
deadline_s: 45.0         # overall, retries included; past it λ_{t−1} stays
cache:
  mode: replay           # replay | record | refresh | off
  dir: ${paths.root}/cache
  records: ${.dir}/llm   # the committed records
