# Any OpenAI-compatible chat-completions server: vLLM, Ollama, or DashScope's compatible mode
# (base_url=https://dashscope.aliyuncs.com/compatible-mode/v1 api_key_env=DASHSCOPE_API_KEY model=qwen-plus).
provider: openai
model: Qwen/Qwen2.5-7B-Instruct
task: edit               # edit: numeric edits of λ (the paper's); choices: a word per parameter group (adapt.choices)
shots: 0                 # choices only: worked examples before the question, in order from `exemplars`
exemplars: ${paths.root}/data/llm/exemplars.jsonl
api_key_env: null        # the environment variable holding the key; null: a local server without keys
base_url: http://127.0.0.1:8000/v1
sampling:
  temperature: 0.0
  seed: 0
  response_format: {type: json_object}
timeout_s: 20.0
max_retries: 3
backoff_s: 0.5
deadline_s: 45.0
cache:
  mode: replay           # every provider replays by default; record with llm.cache.mode=record
  dir: ${paths.root}/cache
  records: ${.dir}/llm   # the committed records
