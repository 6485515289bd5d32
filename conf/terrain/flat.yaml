# Flat ground; start at x = 0, goal x ahead.
name: flat
goal_x: 2.5
map_resolution: 0.0625   # height-map cell (m), ≤ d_m
