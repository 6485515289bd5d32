"""The job runner: one Hydra job = one stage (or ``stage=all``: every stage, in order).

For each stage: seed every RNG from ``cfg.seed``, open its MLflow run, call the stage, write
``metrics.json`` and log the same numbers to MLflow.
"""

import logging
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from pipeline.checks import check
from pipeline.results import Scalar
from pipeline.stages import record, run_stage
from pipeline.tracking.callbacks import sweep_dir_if_multirun
from pipeline.tracking.mlflow import MlflowRun, config_hash, job_run

log = logging.getLogger(__name__)


def run_all(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    """Every listed stage in dependency order, each in ``out_dir/<stage>`` under a child run."""
    merged: dict[str, Scalar] = {}
    for name in cfg.stage.stages:
        sub = out_dir / name
        sub.mkdir(parents=True, exist_ok=True)
        with run.child(name) as child:
            child.set_tags({"hydra.output_dir": str(sub), "stage": name, "config_hash": config_hash(cfg)})
            merged.update({f"{name}.{k}": v for k, v in run_stage(name, cfg, sub, child).items()})
    return merged


def run_job(cfg: DictConfig) -> dict[str, Scalar]:
    check(cfg)  # before any run is opened: a bad value ends here, in one line naming its key
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    name = cfg.stage.name
    with job_run(cfg, out_dir, name, sweep_dir_if_multirun()) as run:
        try:
            if name == "all":
                metrics = record(run_all(cfg, out_dir, run), out_dir, run)
            else:
                metrics = run_stage(name, cfg, out_dir, run)
        except Exception:
            log_traceback(f"stage {name} failed")
            raise
    return metrics


def log_traceback(message: str) -> None:
    """The current exception's traceback into the job's log file only: the terminal gets one line."""
    files = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    tb = logging.getLogger("pipeline.traceback")
    tb.handlers, tb.propagate = files, False
    tb.exception(message)
