"""Stage ``compare``: Table II (Sec. V-D) from a ``stage=control`` multirun.

``python -m pipeline stage=compare compare.sweep_dir=multirun/control/<timestamp>``
Read every job's raw indicators → mean over repeats per (terrain, method) → Stability, Swing,
Shock and the aggregate under the paper's and the physical normalisation (eq. 20) → improvements
of each method over each other → comparison.{csv,md,json}, figures.
"""

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pipeline.control.geometric import FlipperRules
from pipeline.errors import InputError
from pipeline.metrics.breakdown import PHASES, TRACKING, phase_maxima
from pipeline.metrics.comparison import runs_of, write_comparison, write_sensitivity, write_tuning
from pipeline.metrics.indicators import LABELS
from pipeline.results import (
    EPISODE_FILE,
    INDICATORS_FILE,
    Scalar,
    join_overrides,
    override_values,
    split_overrides,
)
from pipeline.sim.episode import Observation
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain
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


def course_columns(job_dir: Path) -> dict[str, float]:
    """One job's indicator maxima in each phase of its course and its flippers' tracking error against
    the geometric rules' targets (``metrics.breakdown``), from its logs; NaN where it has no fixed course
    (``terrain.randomize``) or no flipper rules (PPO)."""
    cfg = OmegaConf.load(job_dir / ".hydra" / "config.yaml")
    out = dict.fromkeys([f"{phase}.{name}" for phase in PHASES for name in LABELS] + list(TRACKING), float("nan"))
    d_m, robot = float(cfg.sim.sensing.d_m), cfg.robot
    if not cfg.terrain.get("randomize"):
        terrain = build_terrain(TerrainSpec.from_config(cfg.terrain), d_m)
        half_length = float(robot.flipper.pivot_x + robot.flipper.length + robot.flipper.tip_radius)
        out |= phase_maxima(dict(np.load(job_dir / INDICATORS_FILE)), terrain.feature_span, half_length)
    rules = cfg.controller.get("rules") or cfg.controller.get("flipper_reference")
    if rules is not None:
        flipper_rules = FlipperRules.from_config(rules, robot, d_m)
        log = np.load(job_dir / EPISODE_FILE)
        targets = np.array([flipper_rules.targets(Observation(t, s, m, h, r, np.zeros((0, 6)), 0.0, np.zeros((0, 3))))
                            for t, s, m, h, r in zip(log["t"], log["state"], log["height_sequence"], log["history"],
                                                     log["rates"], strict=True)])
        errors = log["state"][:, 3:5] - targets
        out |= dict(zip(TRACKING, np.sqrt(np.mean(errors**2, axis=0)).tolist(), strict=True))
    return out


def with_course_columns(runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` with every job's ``course_columns``."""
    return runs.assign(**pd.DataFrame([course_columns(Path(job)) for job in runs["job_dir"]], index=runs.index))


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    sweep_dir = Path(cfg.compare.sweep_dir) if cfg.compare.sweep_dir else latest_sweep(Path(cfg.paths.root))
    summary, paths = write_comparison(with_course_columns(runs_of(sweep_dir)), compare_config(cfg), int(cfg.seed),
                                      out_dir)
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


def log_on_parent(config: DictConfig, sweep_dir: Path, paths: list[Path]) -> None:
    """A multirun callback's files, logged on the sweep's parent MLflow run (where it has one)."""
    parent = tracking.parent_run_id_for(sweep_dir)
    if parent is not None:
        tracking.log_artifacts(tracking.TrackingSpec.from_config(config), parent, paths)


class ComparisonCallback(Callback):
    """At the end of a controller multirun (``+experiment=compare``): the Table II analogue in
    ``<sweep dir>/comparison/``, logged on the parent run (this callback ends before the parent's)."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        summary, paths = write_comparison(with_course_columns(runs_of(sweep_dir)), compare_config(config),
                                          int(config.seed), sweep_dir / "comparison")
        log_on_parent(config, sweep_dir, paths)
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
        log_on_parent(config, sweep_dir, paths)
        log.info("sensitivity: %s", paths[1])


TUNING_AXES = ("terrain", "repeat", "+experiment")  # what pairs a job with the reference's, and the experiment


def tuning_runs(sweep_dir: Path, reference_sweep: Path) -> pd.DataFrame:
    """A tuning multirun's jobs, each labelled by its ``configuration`` (its overrides besides terrain and
    repeat), with the reference controller's jobs on the same seeds (``reference_sweep``)."""
    if not reference_sweep.is_dir() or not any(reference_sweep.glob("*/metrics.json")):
        raise InputError(f"tuning: the reference sweep {reference_sweep} holds no finished job (run "
                         "python -m pipeline +experiment=tuning_reference first)")
    tuned = with_course_columns(runs_of(sweep_dir))
    tuned["configuration"] = [join_overrides([o for o in split_overrides(cell)
                                              if o.partition("=")[0] not in TUNING_AXES])
                              for cell in tuned["overrides"]]
    return pd.concat([with_course_columns(runs_of(reference_sweep)).assign(configuration=""), tuned],
                     ignore_index=True)


class TuningCallback(Callback):
    """At the end of a tuning multirun (``+experiment=nmpc_tuning``): every swept configuration of the
    fixed NMPC against the geometric controller on the same tuning seeds (``reference_sweep``, written by
    ``+experiment=tuning_reference``), ranked by the paired gap, in ``<sweep dir>/tuning/``."""

    def __init__(self, reference_sweep: str) -> None:
        self.reference_sweep = Path(reference_sweep)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        compare = compare_config(config)
        _, paths = write_tuning(tuning_runs(sweep_dir, self.reference_sweep), compare["scales"],
                                int(compare["bootstrap"]["resamples"]), int(config.seed), sweep_dir / "tuning")
        log_on_parent(config, sweep_dir, paths)
        log.info("tuning: %s", paths[1])
