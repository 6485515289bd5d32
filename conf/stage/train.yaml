# Fit the neural kinematics on the dataset of this config (model/ for architecture, loss, training).
name: train
