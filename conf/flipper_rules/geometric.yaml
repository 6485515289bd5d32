# The geometric flipper rules (pipeline/control/geometric.py, FlipperRules): target angles from M_t.
# The geometric controller tracks them (controller/geometric.yaml); the NMPC uses them as its flipper references.
reach_margin: 0.10       # ground samples up to flipper length + this past a pivot count (m)
clearance: 0.07          # tip wheel kept this far above the ground samples (m)
drop_deg: 30.0           # front pair (tip down) before a drop while level
flight_dip_deg: 10.0     # on a rising flight the front pair dips at most this below the chassis
pitch_max_deg: 38.0      # pitch guard: rear pair pushes down beyond this
level_tolerance_deg: 6.0
edge_tolerance: 0.04     # height changes below this are flat (m)
