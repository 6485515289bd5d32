"""Traversal-quality metrics (paper Sec. V-D): raw indicators per run."""
