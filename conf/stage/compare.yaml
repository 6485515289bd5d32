# Table II from a stage=control multirun (compare.sweep_dir): penalties, aggregate, improvements, figures.
name: compare
