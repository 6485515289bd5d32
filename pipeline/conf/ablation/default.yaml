# Loss ablation (Sec. V-C): Types 1–3 × seeds, window protocol with H = 10.
types: [1, 2, 3]
seeds: [0, 1, 2]
horizon: 10
