# Generalisation course (Sec. V-E): one course, blocks of several heights.
defaults: [flat, _self_]
name: multi_height
kind: multi_height
heights: [0.10, 0.15, 0.20, 0.25]   # 0.10 and 0.25 lie outside the training risers (data.terrains)
length: 0.6
gap: 1.2
goal_x: null
randomize: {}
