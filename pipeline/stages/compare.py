"""Stage ``compare``: Table II (Sec. V-D) from a ``stage=control`` multirun.

``python -m pipeline stage=compare compare.sweep_dir=multirun/control/<timestamp>``
Read every job's raw indicators → mean over repeats per (terrain, method) → Stability, Swing,
Shock and the aggregate under the paper's and the physical normalisation (eq. 20) → improvements
of each method over each other → comparison.{csv,md,json}, figures.
"""

import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pipeline.errors import InputError
from pipeline.metrics.comparison import runs_of, write_comparison, write_sensitivity
from pipeline.results import Scalar, override_values, split_overrides
from pipeline.tracking import mlflow as tracking
from pipeline.tracking.mlflow import MlflowRun

log = logging.getLogger(__name__)


def compare_config(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg.compare, resolve=True)


def latest_sweep(root: Path) -> Path:
    sweeps = sorted(p for p in (root / "multirun" / "control").glob("*") if p.is_dir())
    if not sweeps:
        raise InputError(f"compare.sweep_dir: no stage=control multirun under {root / 'multirun' / 'control'} "
                         "(run python -m pipeline +experiment=compare)")
    return sweeps[-1]


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    sweep_dir = Path(cfg.compare.sweep_dir) if cfg.compare.sweep_dir else latest_sweep(Path(cfg.paths.root))
    summary, paths = write_comparison(runs_of(sweep_dir), compare_config(cfg), int(cfg.seed), out_dir)
    for path in paths:
        run.log_artifact(path)
    metrics: dict[str, Scalar] = {"sweep_dir": str(sweep_dir)}
    metrics |= {f"aggregate.{m}": v for m, v in summary["aggregate"].items()}
    metrics |= {f"aggregate_physical.{m}": v for m, v in summary["aggregate_physical"].items()}
    metrics |= {f"improvement_pct.{a}_over_{b}": v for a, row in summary["improvement_pct"].items()
                for b, v in row.items() if v is not None}
    metrics |= {f"success_rate.{t}.{m}": r["success_rate"] for t, rows in summary["terrains"].items()
                for m, r in rows.items()}
    return metrics


class ComparisonCallback(Callback):
    """At the end of a controller multirun (``+experiment=compare``): the Table II analogue in
    ``<sweep dir>/comparison/``, logged on the parent run (this callback ends before the parent's)."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        summary, paths = write_comparison(runs_of(sweep_dir), compare_config(config), int(config.seed),
                                          sweep_dir / "comparison")
        parent = tracking.parent_run_id_for(sweep_dir)
        if parent is not None:
            tracking.log_artifacts(tracking.TrackingSpec.from_config(config), parent, paths)
        log.info("comparison: %s; aggregate penalty (paper normalisation) %s", paths[1], summary["aggregate"])


class SensitivityCallback(Callback):
    """At the end of a ``+experiment=sensitivity_<class>`` multirun: the probes against λ_0 in
    ``<sweep dir>/sensitivity/`` (``make sensitivity`` copies them to ``reports/sensitivity/``)."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        runs = runs_of(sweep_dir)
        runs["probe"] = [override_values(split_overrides(cell)).get("controller.oracle_keys")
                         for cell in runs["overrides"]]
        runs["oracle_class"] = str(config.controller.oracle_class)
        _, paths = write_sensitivity(runs, compare_config(config)["scales"], int(config.compare.bootstrap.resamples),
                                     int(config.seed), sweep_dir / "sensitivity")
        parent = tracking.parent_run_id_for(sweep_dir)
        if parent is not None:
            tracking.log_artifacts(tracking.TrackingSpec.from_config(config), parent, paths)
        log.info("sensitivity: %s", paths[1])
