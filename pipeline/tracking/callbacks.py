"""Hydra callbacks: one MLflow parent run per multirun, created in the launcher process (the
comparison's callback lives with its stage, ``pipeline.stages.compare``).

Creating the parent (and with it the SQLite schema and the experiment) before any worker starts
means parallel workers never race on first-time database initialisation. Workers find the parent
id in a file in the sweep dir (see ``pipeline.tracking.mlflow.job_run``).
"""

import atexit
import logging
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pipeline.results import headline_keys, markdown_table, sweep_rows, write_table
from pipeline.tracking import mlflow as tracking

log = logging.getLogger(__name__)
MULTI_HOST = ("SlurmLauncher", "RayLauncher")  # launchers whose jobs may run on other machines


class MlflowMultirunCallback(Callback):
    def __init__(self) -> None:
        self._parent: str | None = None
        self._tracking: tracking.TrackingSpec | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        launcher = str(config.hydra.launcher.get("_target_", ""))
        self._tracking = spec = tracking.TrackingSpec.from_config(config)
        if any(name in launcher for name in MULTI_HOST) and spec.uri.startswith("sqlite:"):
            log.warning("%s may run jobs on several hosts, and a SQLite tracking database is not safe to share "
                        "between hosts (file locks over NFS): start an MLflow server and set "
                        "tracking.mlflow.uri=http://<host>:<port> (docs/cluster.md, 'Beyond one machine')",
                        launcher.rsplit(".", 1)[-1])
        sweep_dir = Path(config.hydra.sweep.dir)
        self._parent = tracking.start_parent_run(spec, sweep_record(config, sweep_dir), sweep_dir)
        # A failed job makes Hydra raise before on_multirun_end; the parent must still end.
        atexit.register(tracking.end_parent_run, spec, self._parent)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        """Write one table of every job's metrics (summary.csv/.md, the stage's headline columns first), print
        its headline part, then end the parent."""
        sweep_dir = Path(config.hydra.sweep.dir)
        rows = sweep_rows(sweep_dir)
        if rows and self._parent is not None:
            headline = list(config.stage.headline)
            paths = write_table(rows, sweep_dir / "summary", headline)
            tracking.log_artifacts(self._tracking, self._parent, paths)
            keys = list(dict.fromkeys(k for row in rows for k in row))
            common = set.intersection(*(set(str(r["overrides"]).split()) for r in rows))
            varied = [{**r, "overrides": " ".join(t for t in str(r["overrides"]).split() if t not in common)}
                      for r in rows]
            print(markdown_table(varied, ["job", "overrides", *headline_keys(keys, headline)[:7]]), end="")
            print(f"{len(rows)} jobs; every metric: {paths[1]}", flush=True)
        if self._parent is not None:
            tracking.end_parent_run(self._tracking, self._parent)


def sweep_record(config: DictConfig, sweep_dir: Path) -> tracking.JobRecord:
    """The multirun's parent run: ``multirun/<stage>/<sweep folder>``, tagged with the stage, the config hash and
    the command's overrides; its params are the sweep's definition (the sweeper and its search space)."""
    name = f"multirun/{config.stage.name}/{sweep_dir.name}"
    tags = {"stage": str(config.stage.name), "config_hash": tracking.config_hash(config),
            "sweep.overrides": " ".join(config.hydra.overrides.task)[:5000]}
    sweeper = OmegaConf.to_container(config.hydra.sweeper, resolve=False)
    space = {f"sweep.params.{k}": v for k, v in (sweeper.get("params") or {}).items()}
    params = {"sweep.sweeper": sweeper.get("_target_", "?"), **space,
              **{f"sweep.{k}": v for k, v in sweeper.items() if k in ("n_trials", "direction", "study_name")}}
    return tracking.JobRecord(name, tags, params)


def sweep_dir_if_multirun() -> Path | None:
    from hydra.types import RunMode

    hc = HydraConfig.get()
    return Path(hc.sweep.dir) if hc.mode == RunMode.MULTIRUN else None
