# Generalisation (Sec. V-E, Fig. 7): the multi-height course with the same initial λ, no retraining.
defaults:
  - /terrain@course: multi_height
  - _self_

margin_m: 0.3     # a block counts as passed once the robot's centre is this far beyond its end
