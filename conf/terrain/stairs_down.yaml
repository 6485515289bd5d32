# Stair descent (Sec. V-D): start on the top platform, descend the flight.
defaults: [flat, _self_]
name: stairs_down
kind: stairs_down
steps: 5
riser: 0.17
tread: 0.29
landing: 1.5           # bottom run after the last step
goal_x: null
randomize: {}
