# Offline, deterministic regulator — NOT an LLM (pipeline/adapt/clients.py, RulesClient). The default
# until a recorded LLM cache exists. It reads the prompt's context (terrain class, instruction) and
# answers through the same path as an LLM: response text → extraction → gate → cache (provider rules).
provider: rules
model: rules-v1          # the cache key's model is this plus a hash of the rule table
task: edit               # edit: numeric edits of λ (the paper's); choices: a word per parameter group (adapt.choices)
shots: 0                 # choices only: worked examples before the question, in order from `exemplars`
exemplars: ${paths.root}/data/llm/exemplars.jsonl
# Every rule whose `terrain` holds the class ahead and any of whose `keywords` occurs in the
# instruction (none: always) contributes its edits; later rules override earlier ones.
# Revised on evidence (make sensitivity, reports/sensitivity/: each candidate edit alone on the fixed NMPC,
# 10 repeats paired with λ_0 on seeds apart from the comparison's; improvement of the physical aggregate,
# 90 % interval): an edit stays when it keeps every run succeeding and its point estimate helps.
rules:
  - name: flat-efficient    # flat under the whole footprint: back to λ_0 (controller.params) for all the
    terrain: [flat]         # climb and descent edit (the earlier v_ref 0.35 here sped the robot into obstacles)
    edits: {v_ref: 0.30, v_max: 0.35, du_max: 0.18, W_pitch: 15.0, W_front: 5.0, W_rear: 5.0, Kp_front: 2.0,
            Kp_rear: 2.0}
  - name: climb-steady      # stairs_up: W_front/W_rear 8 +5.1 % [−0.8, +10.9], Kp 2.5 +3.2 % [−6.2, +12.3],
    terrain: [ascend]       # W_pitch 20 +0.9 % [−7.9, +8.9]; v_ref 0.25 dropped: 6 of 10 runs stall at a riser
    edits: {W_pitch: 20.0, W_front: 8.0, W_rear: 8.0, Kp_front: 2.5, Kp_rear: 2.5}
  - name: descend-gently    # stairs_down: v_ref 0.15 / v_max 0.25 +19.4 % [+11.1, +26.0], du_max 0.10 +1.8 %
    terrain: [descend]      # [−8.0, +11.1]; dropped (each made it worse): W_pitch 25 −3.2 %, W_z 1.0 −1.0 %,
    keywords: [gentl, impact, careful, slow, smooth]   # R_v 0.01 −0.5 %, α_sm 0.6 −4.9 %, Kp 2.5 −3.0 %
    edits: {v_ref: 0.15, v_max: 0.25, du_max: 0.10}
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
