# Train f_θ to early-stopping convergence on the configured dataset; target ≤ 60 s on CPU.
name: train
target_s: 60.0
