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
from omegaconf import DictConfig

from pipeline.results import sweep_rows, write_table
from pipeline.tracking import mlflow as tracking

log = logging.getLogger(__name__)


class MlflowMultirunCallback(Callback):
    def __init__(self) -> None:
        self._parent: str | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        name = f"multirun:{config.stage.name}"
        self._parent = tracking.start_parent_run(config, sweep_dir, name)
        # A failed job makes Hydra raise before on_multirun_end; the parent must still end.
        atexit.register(tracking.end_parent_run, config, self._parent)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        """Write one comparison table of every job's metrics (summary.csv/.md), then end the parent."""
        sweep_dir = Path(config.hydra.sweep.dir)
        rows = sweep_rows(sweep_dir)
        if rows and self._parent is not None:
            paths = write_table(rows, sweep_dir / "summary")
            tracking.log_artifacts(config, self._parent, paths)
            log.info("multirun summary: %s", paths[1])
        if self._parent is not None:
            tracking.end_parent_run(config, self._parent)


def sweep_dir_if_multirun() -> Path | None:
    from hydra.types import RunMode

    hc = HydraConfig.get()
    return Path(hc.sweep.dir) if hc.mode == RunMode.MULTIRUN else None
