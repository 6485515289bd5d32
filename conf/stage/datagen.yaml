# Perturbed geometric-controller episodes → the kinematics dataset (parameters in data/).
name: datagen
