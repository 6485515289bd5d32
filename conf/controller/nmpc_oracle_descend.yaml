# The fixed NMPC with the descend class's λ from the start (nmpc_oracle.yaml).
defaults:
  - nmpc_oracle
  - _self_

oracle_class: descend
