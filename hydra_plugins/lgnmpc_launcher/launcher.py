"""Hydra's joblib launcher, each job of a sweep composed once.

Hydra composes every job of a sweep twice: the sweeper composes the whole batch in the main process, to fail
early on a bad override (``Sweeper.validate_batch_is_legal``), and the joblib worker composes the job again
(``execute_job``). Composition is the larger part of a short job's overhead for a config of many groups, so
this launcher keeps what the sweeper composed, pickled, and sends it with the job: the worker unpickles it
instead. A job the sweeper did not compose (the Optuna sweeper does not validate) is composed by the worker,
as before. Everything else is the joblib launcher's: its options, its loky processes, its ``execute_job``.

The sweeper and the launcher share one ``HydraContext`` (the sweeper's ``setup`` hands it over): the launcher
puts its keeper in the context's ``config_loader``, so the sweeper's validation composes through it.

``hydra/launcher=local_parallel`` is its config (``LocalParallelConf``): one worker per core of a 2-core machine.
Hydra's plugin scan imports this module at every launch, so joblib itself is imported only by ``launch``.
"""

import logging
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, configure_log, filter_overrides, setup_globals
from hydra.types import HydraContext, TaskFunction
from hydra_plugins.hydra_joblib_launcher.config import JobLibLauncherConf
from hydra_plugins.hydra_joblib_launcher.joblib_launcher import JoblibLauncher
from omegaconf import DictConfig

log = logging.getLogger(__name__)


class _Loader:
    """A config loader that answers ``load_sweep_config`` itself and hands the rest to Hydra's (``loader``)."""

    loader: Any

    def __getattr__(self, name: str) -> Any:
        if name == "loader":  # not set yet: an instance being unpickled
            raise AttributeError(name)
        return getattr(self.loader, name)


class _KeepComposed(_Loader):
    """The main process's config loader, keeping each job's composition (pickled) until its launch."""

    def __init__(self, loader: Any) -> None:
        self.loader, self.kept = loader, {}

    def load_sweep_config(self, master_config: DictConfig, sweep_overrides: list[str]) -> DictConfig:
        config = self.loader.load_sweep_config(master_config, sweep_overrides)
        self.kept[tuple(sweep_overrides)] = pickle.dumps(config)
        return config


class _Composed(_Loader):
    """A worker's config loader for one job: that job's config as the main process composed it."""

    def __init__(self, loader: Any, composed: bytes) -> None:
        self.loader, self.composed = loader, composed

    def load_sweep_config(self, master_config: DictConfig, sweep_overrides: list[str]) -> DictConfig:
        return pickle.loads(self.composed)


class ComposedOnceLauncher(JoblibLauncher):
    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.keeper = _KeepComposed(hydra_context.config_loader)
        hydra_context.config_loader = self.keeper  # the sweeper's context too: its validation keeps what it composes
        super().setup(hydra_context=replace(hydra_context, config_loader=self.keeper.loader),
                      task_function=task_function, config=config)

    def _context(self, overrides: Sequence[str]) -> HydraContext:
        """The context a job travels with: the plain loader, or one that hands over the kept composition."""
        assert self.hydra_context is not None
        composed = self.keeper.kept.pop(tuple(overrides), None)
        if composed is None:
            return self.hydra_context
        return replace(self.hydra_context, config_loader=_Composed(self.hydra_context.config_loader, composed))

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        """The joblib launcher's ``launch``, each job with its own context (``_context``)."""
        from hydra_plugins.hydra_joblib_launcher._core import execute_job, process_joblib_cfg
        from joblib import Parallel, delayed

        setup_globals()
        assert self.config is not None and self.task_function is not None
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        joblib_cfg = self.joblib
        joblib_cfg["backend"] = "loky"  # as the joblib launcher: Hydra does not work with the threading backend
        process_joblib_cfg(joblib_cfg)
        log.info("Joblib.Parallel(%s) is launching %d jobs", ",".join(f"{k}={v}" for k, v in joblib_cfg.items()),
                 len(job_overrides))
        log.info("Launching jobs, sweep output dir : %s", sweep_dir)
        for idx, overrides in enumerate(job_overrides):
            log.info("\t#%d : %s", idx, " ".join(filter_overrides(overrides)))
        singleton_state = Singleton.get_state()
        runs = Parallel(**joblib_cfg)(
            delayed(execute_job)(initial_job_idx + idx, overrides, self._context(overrides), self.config,
                                 self.task_function, singleton_state)
            for idx, overrides in enumerate(job_overrides))
        assert isinstance(runs, list) and all(isinstance(run, JobReturn) for run in runs)
        return runs


@dataclass
class LocalParallelConf(JobLibLauncherConf):
    _target_: str = "hydra_plugins.lgnmpc_launcher.launcher.ComposedOnceLauncher"
    n_jobs: int = 2


ConfigStore.instance().store(group="hydra/launcher", name="local_parallel", node=LocalParallelConf,
                             provider="lgnmpc_launcher")
