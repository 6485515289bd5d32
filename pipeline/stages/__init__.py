"""One module per Hydra stage. Each exposes ``run(cfg, out_dir, run) -> metrics``.

A stage takes the composed config, writes its artifacts under ``out_dir`` and returns its headline
numbers; ``run_stage`` seeds it and keeps the results contract (``metrics.json`` and MLflow), for the
job runner (``pipeline.app``) and for the stages that run others (``verify``).
"""

import importlib
import logging
import multiprocessing as mp
from multiprocessing.pool import Pool
from pathlib import Path
from types import ModuleType

from omegaconf import DictConfig, OmegaConf

from pipeline import timing
from pipeline.checks import check
from pipeline.errors import ConfigError
from pipeline.results import Scalar, validate_metrics, write_metrics
from pipeline.seeding import seed_everything
from pipeline.sim.specs import RobotSpec, SimSpec, TerrainSpec
from pipeline.tracking.mlflow import MlflowRun

log = logging.getLogger(__name__)

STAGES: dict[str, str] = {
    "bench": "pipeline.stages.bench",
    "imu": "pipeline.stages.imu",
    "control": "pipeline.stages.control",
    "datagen": "pipeline.stages.datagen",
    "train": "pipeline.stages.train",
    "ablation": "pipeline.stages.ablation",
    "compare": "pipeline.stages.compare",
    "train_ppo": "pipeline.stages.train_ppo",
    "generalize": "pipeline.stages.generalize",
    "report": "pipeline.stages.report",
    "verify": "pipeline.stages.verify",
}


def spawn_pool(workers: int) -> Pool:
    """Worker processes for a stage's independent jobs (episodes, models), started by spawn."""
    if mp.get_start_method(allow_none=True) not in (None, "spawn", "fork", "forkserver"):
        # a joblib (loky) worker: spawned children inherit its start method 'loky', which plain
        # multiprocessing cannot find, and the pool respawns them forever
        mp.set_start_method("spawn", force=True)
    return mp.get_context("spawn").Pool(workers)


def load(name: str) -> ModuleType:
    if name not in STAGES:
        raise ConfigError(f"stage {name!r} is not implemented; available: {', '.join(sorted(STAGES))}")
    return importlib.import_module(STAGES[name])


def record(metrics: dict[str, object], out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    """The results contract: validated metrics to ``metrics.json`` and the same to MLflow."""
    clean = validate_metrics(metrics)
    path = write_metrics(out_dir, clean)
    run.log_metrics(clean)
    run.log_artifact(path)
    return clean


def check_job(cfg: DictConfig) -> None:
    """What a job's config must satisfy before any run is opened, or one line naming the key: the plain
    checks (``checks.check``), then the typed specs of the simulator, the robot and the terrain, and of the
    NMPC the config holds (``NmpcSpec``: the solver's options, the horizon, the bounds), whichever stage runs."""
    check(cfg)
    SimSpec.from_config(cfg.sim)
    RobotSpec.from_config(cfg.robot)
    TerrainSpec.from_config(cfg.terrain)
    if OmegaConf.select(cfg, "controller.horizon", default=None) is not None:
        from pipeline.control.specs import NmpcSpec

        NmpcSpec.from_config(cfg)


def run_stage(name: str, cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    """Stage ``name`` seeded from ``cfg.seed`` into ``out_dir``, its metrics recorded."""
    with timing.phase("imports"):
        module = load(name)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(int(cfg.seed))
    log.info("stage %s → %s", name, out_dir)
    metrics = module.run(cfg, out_dir, run)
    with timing.phase("finish"):
        return record(metrics, out_dir, run)
