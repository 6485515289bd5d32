# Attribution row (issue: does guidance help?): the adaptive controller's instructions and freezes with an
# empty rule table — no regulator is asked, λ stays λ_0 — so its gap to nmpc_fixed is the freezes' cost.
defaults:
  - nmpc_adaptive
  - _self_

name: nmpc_freeze_only
guidance:
  edits: false
