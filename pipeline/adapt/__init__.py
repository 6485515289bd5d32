"""Language-guided terrain adaptation (paper Sec. III-D): editable set, extraction, safety gate."""
