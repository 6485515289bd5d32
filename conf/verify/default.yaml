# stage=verify: re-run rows of a ledger in strict replay (llm.cache.mode=replay, a fresh local cache
# holding only `records`) and compare every deterministic metric exactly.
ledger: ${paths.root}/reports/runs.csv
records: ${paths.root}/cache/llm   # the committed LLM records the rows may replay; nothing else is served
limit: null                        # the first N selected rows; null: all
section: null                      # comparison | generalization | sweep | regulators | preferences; null: all
controller: null                   # one controller's rows; null: all
row_timeout_s: 900                 # a row's episode past this wall time is "timed out" (rebuilding a store is not counted)
regenerate: make run               # named when rows differ: what rebuilds this ledger if the change is intended
