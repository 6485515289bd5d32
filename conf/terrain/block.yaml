# Single-block crossing (Sec. V-D): climb onto a block and down again.
defaults: [flat, _self_]
name: block
kind: block
height: 0.15
length: 0.6
goal_x: null           # null: goal_margin past the block
randomize: {}          # e.g. {height: [0.15, 0.20]}
