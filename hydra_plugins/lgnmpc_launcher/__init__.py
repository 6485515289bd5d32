"""``hydra/launcher=local_parallel``: Hydra's joblib launcher, each job of a sweep composed once (launcher.py).
A Hydra plugin lives in the ``hydra_plugins`` namespace, where Hydra's plugin scan finds it."""
