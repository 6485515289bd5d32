# @package _global_
# Real-time factor of one process: geometric controller on stairs_up (terrain=... varies it).
defaults:
  - override /terrain: stairs_up
  - override /controller: geometric

bench:
  name: sim
  episodes: 2
  physics_probe_steps: 200
  target_rtf: 20.0
