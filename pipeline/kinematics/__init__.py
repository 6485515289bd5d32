"""Terrain-conditioned neural kinematics (paper Sec. III-B, V-B/C): data, model, loss, training, evaluation."""
