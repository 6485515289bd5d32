# Stair ascent (Sec. V-D): `terrain.riser=0.19 terrain.tread=0.27` on the command line.
defaults: [flat, _self_]
name: stairs_up
kind: stairs_up
steps: 5
riser: 0.17
tread: 0.29
landing: 1.5           # top landing length
goal_x: null           # null: goal_margin past the top edge
randomize: {}          # e.g. {riser: [0.15, 0.20], tread: [0.28, 0.30]}
