# Offline, deterministic regulator — NOT an LLM (pipeline/adapt/clients.py, RulesClient). The default
# until a recorded LLM cache exists. It reads the prompt's context (terrain class, instruction) and
# answers through the same path as an LLM: response text → extraction → gate → cache (provider rules).
provider: rules
model: rules-v1          # the cache key's model is this plus a hash of the rule table
# Every rule whose `terrain` holds the class ahead and any of whose `keywords` occurs in the
# instruction (none: always) contributes its edits; later rules override earlier ones.
rules:
  - name: flat-efficient
    terrain: [flat]
    edits: {v_ref: 0.35, v_max: 0.5, W_pitch: 15.0, W_z: 0.5, du_max: 0.18, alpha_sm: 0.8}
  - name: climb-steady
    terrain: [ascend]
    edits: {v_ref: 0.25, W_pitch: 20.0, W_front: 8.0, W_rear: 8.0, Kp_front: 2.5, Kp_rear: 2.5}
  - name: descend-gently
    terrain: [descend]
    keywords: [gentl, impact, careful, slow, smooth]
    edits: {v_ref: 0.15, v_max: 0.25, W_pitch: 25.0, W_z: 1.0, R_v: 0.01, du_max: 0.10, alpha_sm: 0.6,
            Kp_front: 2.5, Kp_rear: 2.5}
  - name: hurry
    terrain: [flat, ascend, descend]
    keywords: [fast, quick, hurry]
    edits: {v_ref: 0.40, v_max: 0.5}
timeout_s: 1.0
max_retries: 0
backoff_s: 0.0
deadline_s: 1.0
cache:
  mode: replay           # records only when asked (llm.cache.mode=record: `make run` does); verify and CI never record
  dir: ${paths.root}/cache
  records: ${.dir}/llm   # the committed records (reports/runs.csv names the ones the report used)
