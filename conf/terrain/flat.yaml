# Flat ground; start at x = 0, goal 2.5 m ahead.
name: flat
kind: flat
start_x: 0.0
feature_x: 1.0         # where the course's feature starts (none here)
goal_x: 2.5
goal_margin: 0.6
width: 3.0
map_resolution: 0.0625 # height-map cell (m), ≤ d_m
randomize: {}
