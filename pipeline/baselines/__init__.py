"""Baselines the paper compares against (Sec. V-D): PPO."""
