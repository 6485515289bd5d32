"""The job runner: one Hydra job = one stage (or ``stage=all``: every stage, in order).

For each stage: seed every RNG from ``cfg.seed``, open its MLflow run, call the stage, write
``metrics.json`` and log the same numbers to MLflow; at the end, where the job's time went
(``timing.json``).
"""

import logging
import os
import time
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from pipeline import timing
from pipeline.results import METRICS_FILE, Scalar, headline_keys, is_wall_clock, write_timing
from pipeline.stages import check_job, record, run_stage
from pipeline.tracking.callbacks import sweep_dir_if_multirun
from pipeline.tracking.mlflow import JobRecord, MlflowRun, TrackingSpec, config_hash, job_run

log = logging.getLogger(__name__)


def run_all(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    """Every listed stage in dependency order, each in ``out_dir/<stage>`` under a child run."""
    merged: dict[str, Scalar] = {}
    for name in cfg.stage.stages:
        sub = out_dir / name
        sub.mkdir(parents=True, exist_ok=True)
        tags = {"hydra.output_dir": str(sub), "stage": name, "config_hash": config_hash(cfg)}
        with run.child(f"{name}/s{cfg.seed}", tags) as child:
            merged.update({f"{name}.{k}": v for k, v in run_stage(name, cfg, sub, child).items()})
    return merged


def run_job(cfg: DictConfig) -> dict[str, Scalar]:
    check_job(cfg)  # before any run is opened: a bad value ends here, in one line naming its key
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    name, sweep_dir, t0 = cfg.stage.name, sweep_dir_if_multirun(), time.monotonic()
    try:
        with job_run(TrackingSpec.from_config(cfg), JobRecord.from_config(cfg), out_dir, sweep_dir) as run:
            try:
                if name == "all":
                    metrics = record(run_all(cfg, out_dir, run), out_dir, run)
                else:
                    metrics = run_stage(name, cfg, out_dir, run)
            except Exception:
                log_traceback(f"stage {name} failed")
                raise
        if sweep_dir is None:  # a multirun prints its table at the end instead
            print(summary(cfg, out_dir, metrics, time.monotonic() - t0, run), flush=True)
    finally:
        write_timing(out_dir, timing.end_job())
    return metrics


def _shown(path: Path) -> str:
    """A path as the user can type it: relative to the current directory when inside it."""
    path, here = Path(path).resolve(), Path.cwd().resolve()
    return str(path.relative_to(here)) if path.is_relative_to(here) else str(path)


def summary(cfg: DictConfig, out_dir: Path, metrics: dict[str, Scalar], seconds: float, run: MlflowRun) -> str:
    """What a job leaves on the terminal: its headline numbers (``stage.headline``), where metrics.json and
    the recordings are, and the commands that open them, with the run's page in MLflow's model-training view
    (its UI opens in the GenAI one otherwise)."""
    keys = headline_keys(list(metrics), list(cfg.stage.headline)) or [k for k in metrics if not is_wall_clock(k)]
    shown = ", ".join(f"{k} {metrics[k]:.4g}" if isinstance(metrics[k], float) else f"{k} {metrics[k]}"
                      for k in keys[:8])
    lines = [f"{cfg.stage.run_name} finished in {seconds:.0f} s: {shown}",
             f"  metrics    {_shown(out_dir / METRICS_FILE)}  ({len(metrics)} values)"]
    recordings = sorted(out_dir.glob("*.rrd")) + sorted(out_dir.glob("*/*.rrd"))
    lines += [f"  recording  rerun --bind 127.0.0.1 {_shown(rrd)}" for rrd in recordings[:3]]  # not all interfaces
    tracking = TrackingSpec.from_config(cfg)
    db = tracking.uri.removeprefix("sqlite:///")
    page = f"#/experiments/{run.experiment_id}/runs/{run.run_id}?workflowType=machine_learning"
    if db != tracking.uri:
        lines += [f"  MLflow     mlflow ui --workers 1 --backend-store-uri sqlite:///{_shown(Path(db))}",
                  f"             then http://127.0.0.1:5000/{page}"]
    else:
        lines.append(f"  MLflow     {tracking.uri.rstrip('/')}/{page} (experiment {tracking.experiment})")
    return os.linesep.join(lines)


def log_traceback(message: str) -> None:
    """The current exception's traceback into the job's log file only: the terminal gets one line."""
    files = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    tb = logging.getLogger("pipeline.traceback")
    tb.handlers, tb.propagate = files, False
    tb.exception(message)
