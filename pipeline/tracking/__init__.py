"""Experiment tracking: MLflow runs (metrics, params, artifacts) and Rerun recordings (traces)."""
