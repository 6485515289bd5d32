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
from pipeline.errors import ConfigError, InputError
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
    "train_llm": "pipeline.stages.train_llm",
    "preferences": "pipeline.stages.preferences",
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
    checks (``checks.check``), then the typed specs of the simulator, the robot and the terrain, of the
    NMPC the config holds (``NmpcSpec``: the solver's options, the horizon, the bounds) and of its LLM
    (``LlmSpec``: provider, task, sampling), whichever stage runs."""
    check(cfg)
    SimSpec.from_config(cfg.sim)
    RobotSpec.from_config(cfg.robot)
    TerrainSpec.from_config(cfg.terrain)
    if OmegaConf.select(cfg, "controller.horizon", default=None) is not None:
        from pipeline.control.specs import NmpcSpec

        NmpcSpec.from_config(cfg)
    if OmegaConf.select(cfg, "llm", default=None) is not None:
        from pipeline.adapt.specs import LlmSpec

        LlmSpec.from_config(cfg.llm)  # an unknown llm.task or provider before a store is built or an episode runs
    if "imu" in (OmegaConf.select(cfg, "stage.stages", default=None) or [cfg.stage.name]):
        _check_shared_log(cfg)


def _check_shared_log(cfg: DictConfig) -> None:
    """The default IMU log is a real recording of the project's shared folder (``paths.shared``): without that
    folder, one line says where it was looked for and how to point elsewhere, before ``stage=all`` spends
    its hour on the stages before ``imu``."""
    shared, log_path = Path(cfg.paths.shared), Path(cfg.imu.log)
    if not shared.is_dir() and log_path.is_relative_to(shared):
        raise InputError(f"imu.log: {log_path} does not exist: it is in the shared data folder paths.shared={shared}, "
                         "which is missing; put the project's shared folder there (beside the checkout), set "
                         "PIPELINE_SHARED to it, or give imu.log=<a log>")


def run_stage(name: str, cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    """Stage ``name`` seeded from ``cfg.seed`` into ``out_dir``, its metrics recorded; what it needs from the
    stores and lacks is built first (``build_missing``), before the seeding, so the stage runs as it would
    have with the stores full."""
    with timing.phase("imports"):
        module = load(name)
    out_dir.mkdir(parents=True, exist_ok=True)
    build_missing(cfg, name, out_dir, run)
    seed_everything(int(cfg.seed))
    log.info("stage %s → %s", name, out_dir)
    metrics = module.run(cfg, out_dir, run)
    with timing.phase("finish"):
        return record(metrics, out_dir, run)


# ------------------------------------------------------------------------- artefacts built on demand
# The artefacts a job needs from the stores, built from its config when they are missing: the kinematics
# dataset, the f_θ trained on it, the PPO policy (the chain stage=datagen → stage=train, and stage=train_ppo),
# as stage=verify rebuilds a ledger row's. Each is built once: the jobs of a multirun wait on one lock in the
# work root, and whoever holds it first builds; the others find the entry done. stores.build_missing=false
# refuses instead, in one line naming the commands to run.
NEEDS_MODEL = ("nmpc_fixed", "nmpc_oracle", "nmpc_adaptive")
# What each build takes at the paper's scale on the 2-core machine (docs/experiments.md, `make run`'s split).
ABOUT = {"datagen": "about 30 s for 5000 samples", "train": "about 3 min at 5000 samples",
         "train_ppo": "12–18 min for 100k steps"}
LOCK = ".stores.lock"


def missing(cfg: DictConfig, stage: str) -> list[str]:
    """The stages whose store entries a ``stage`` job of this config needs and lacks, in build order. An
    explicit file (``data.path``, ``model.weights``, ``controller.checkpoint``) is not the store's to build."""
    kind = cfg.controller.get("kind", cfg.controller.name)
    drives = stage in ("control", "generalize")
    chain = []
    if drives and kind == "ppo":
        from pipeline.baselines.ppo import PolicyStore

        if not cfg.controller.get("checkpoint") and not PolicyStore.from_config(cfg).policy.exists():
            chain.append("train_ppo")
    if (drives and kind in NEEDS_MODEL) or stage in ("train", "ablation"):
        from pipeline.kinematics.dataset import DataSpec
        from pipeline.kinematics.weights import ModelStore

        if drives and not cfg.model.get("weights") and not ModelStore.from_config(cfg).weights.exists():
            chain.append("train")
        if (chain or not drives) and not cfg.data.get("path") and not DataSpec.from_config(cfg).store_path.exists():
            chain.insert(0, "datagen")
    return chain


def build_missing(cfg: DictConfig, stage: str, out_dir: Path, run: MlflowRun, build: bool | None = None) -> list[str]:
    """Build what ``missing`` names, each in ``out_dir/<stage>`` under a child run; returns what was built.
    ``build``: whether to (default ``stores.build_missing``); refused, the error names the commands."""
    if not (chain := missing(cfg, stage)):
        return []
    if not (cfg.stores.build_missing if build is None else build):
        commands = " then ".join(f"`lgnmpc stage={s}`" for s in chain)
        raise InputError(f"{stage_needs(cfg, stage, chain)}: run {commands} with this config first, or drop "
                         "stores.build_missing=false to build on demand")
    import torch
    from filelock import FileLock

    built, threads = [], torch.get_num_threads()  # a build sets its own; the job keeps what it had
    with FileLock(str(Path(cfg.paths.root) / LOCK)):
        for name in missing(cfg, stage):  # again: another job may have built them while this one waited
            log.info("%s: building it from this config first (stage=%s, %s)", stage_needs(cfg, stage, [name]), name,
                     ABOUT[name])
            with run.child(f"{stage}/{name}") as child:
                run_stage(name, cfg, out_dir / name, child)
            built.append(name)
    torch.set_num_threads(threads)
    return built


def stage_needs(cfg: DictConfig, stage: str, chain: list[str]) -> str:
    """What is missing, in words: "stage=control controller=nmpc_fixed needs the model (not in .models/…)"."""
    from pipeline.baselines.ppo import PolicyStore
    from pipeline.kinematics.dataset import DataSpec
    from pipeline.kinematics.weights import ModelStore

    what = {"datagen": f"the dataset (not in {DataSpec.from_config(cfg).store_path})",
            "train": f"the model (not in {ModelStore.from_config(cfg).directory})",
            "train_ppo": f"the PPO policy (not in {PolicyStore.from_config(cfg).directory})"}
    job = f"stage={stage}" + (f" controller={cfg.controller.name}" if stage in ("control", "generalize") else "")
    return f"{job} needs " + " and ".join(what[s] for s in chain)
