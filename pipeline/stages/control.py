"""Stage ``control``: one closed-loop episode of a controller on a terrain (Alg. 1's while loop).

``python -m pipeline stage=control controller=geometric terrain=stairs_up``
Build the terrain → reset the episode → observe, command, step until goal / tip-over / timeout →
indicators, ``episode.npz`` (control-rate log), ``imu.npz`` (the simulator's IMU log, readable by
``stage=imu imu.format=sim``), ``episode.rrd``.
"""

from pathlib import Path

from omegaconf import DictConfig

from pipeline.results import Scalar
from pipeline.stages.episode import run_episode
from pipeline.tracking.mlflow import MlflowRun


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    return run_episode(cfg, out_dir, run).metrics
