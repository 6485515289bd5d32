# Terrain-conditioned neural kinematics (Sec. III-B, V-B): residual MLP, linear 5-D increment head.
name: residual_mlp
hidden: 128
blocks: 3
loss_type: 3       # Table I: 1 = L_fit, 2 = + L_over + L_mag + L_reg, 3 = 2 + L_sm
lr: 1.0e-4
batch_size: 2048
