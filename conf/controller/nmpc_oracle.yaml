# Attribution rows: the fixed NMPC with one class's λ from the start (λ_0 plus the rule table's edits for
# that class's instruction; no gate, no switching). Beside nmpc_adaptive they price switching online.
# nmpc_oracle_{flat,ascend,descend} pick the class.
defaults:
  - nmpc_adaptive
  - _self_

name: nmpc_oracle_${.oracle_class}
kind: nmpc_oracle
oracle_class: ???    # flat | ascend | descend
oracle_edits: null   # null: the rule table's edits for the class's instruction; a mapping: these instead
                     # (the sensitivity's candidates, +experiment=sensitivity_<class>)
oracle_keys: null    # null: every edit; a list: only those (one at a time); []: none, λ_0 itself
