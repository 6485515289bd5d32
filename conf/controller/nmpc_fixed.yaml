# Constrained neural MPC with the paper's default parameters (Sec. V-A), λ held fixed.
name: nmpc_fixed
horizon: 12
dt: 0.1
weights: {fwd: 3.0, z: 0.5, pitch: 15.0, front_flipper: 5.0, rear_flipper: 5.0}
input_penalty: {v: 1.0e-3, front_rate: 2.0e-2, rear_rate: 2.0e-2}
pd_gains: {kp_front: 2.0, kd_front: 0.3, kp_rear: 2.0, kd_rear: 0.3}
du_max: 0.18
alpha_sm: 0.8
v_ref: 0.30
v0: 0.12
