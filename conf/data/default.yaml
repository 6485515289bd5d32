# Data generation for the neural kinematics (Sec. V-B): 5k samples of stair ascent and descent, as the
# paper's (no blocks: the single block and the multi-height course are geometry the model never saw).
defaults:
  - /controller@driver: geometric          # the exploration policy's base: the geometric controller
  - /terrain@terrains.stairs_up: stairs_up
  - /terrain@terrains.stairs_down: stairs_down
  - _self_

samples: 5000           # the paper's size
validation_fraction: 0.10   # held out by episode: early stopping and the loss-weight search (the ablation's
                            # test episodes are generated apart, ablation.test)
workers: 2              # parallel episode processes
max_episode_s: 30.0
store: ${paths.root}/.datasets   # datasets by config hash, found again by stage=train / ablation
path: null              # an explicit dataset file instead of the store
perturbation:           # Ornstein–Uhlenbeck noise added to the driver's u = [v, ω_f, ω_r]
  sigma: [0.06, 0.3, 0.3]
  tau_s: 0.6
  min_speed: 0.05       # keep moving forward
terrains:
  stairs_up: {randomize: {riser: [0.15, 0.20], tread: [0.28, 0.30]}}
  stairs_down: {randomize: {riser: [0.15, 0.20], tread: [0.28, 0.30]}}
