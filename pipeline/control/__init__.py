"""Controllers: the geometric flipper baseline; the neural MPC (references, feedforward, solver)."""
