# Import time of the entry point and heavy dependencies (fresh interpreters), and config composition.
name: startup
repeats: 5          # fresh-interpreter imports per module
compose_repeats: 20 # in-process compositions of the primary config
modules: [pipeline.app, mlflow, torch, rerun, pybullet, casadi]
