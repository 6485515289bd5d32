"""``hydra/launcher=local_parallel`` (hydra_plugins/lgnmpc_launcher): Hydra's own launcher suites, and each job of a
sweep composed once, by the sweeper's validation, its config sent to the worker."""

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.test_utils.launcher_common_tests import IntegrationTestSuite, LauncherTestSuite
from hydra.types import HydraContext
from omegaconf import OmegaConf

from hydra_plugins.lgnmpc_launcher.launcher import ComposedOnceLauncher
from pipeline import CONF_DIR


@pytest.fixture(autouse=True)
def _hydra_defaults_without_a_version_base(hydra_restore_singletons) -> None:
    """The suites assume Hydra's defaults with no version_base (a job changes into its folder); a test before
    them in this process may have set this package's 1.3. The singletons are restored afterwards."""
    from hydra.version import _UNSPECIFIED_, VersionBase

    VersionBase.instance().version_base = _UNSPECIFIED_


@pytest.mark.parametrize(("launcher_name", "overrides"), [("local_parallel", [])])
class TestLocalParallelLauncher(LauncherTestSuite):
    """Hydra's suite for a launcher, as the joblib plugin runs it: sweeps of one and two jobs, strict mode and
    a bad key, Hydra's own overrides not swept, a custom resolver in the workers."""


@pytest.mark.parametrize(("task_launcher_cfg", "extra_flags"), [({}, ["-m", "hydra/launcher=local_parallel"])])
class TestLocalParallelLauncherIntegration(IntegrationTestSuite):
    """Hydra's integration suite: job names, working and output folders of a multirun's jobs."""


def test_a_job_travels_with_the_config_the_sweeper_composed() -> None:
    """The sweeper's validation composes through the launcher's keeper; the job's context then hands that
    composition to the worker, equal to a fresh one, once. A job the sweeper did not compose keeps Hydra's
    loader (the worker composes it)."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        loader = GlobalHydra.instance().config_loader()
        master = compose("config", overrides=["stage=control"], return_hydra_config=True)
        context = HydraContext(config_loader=loader, callbacks=None)
        launcher = ComposedOnceLauncher(n_jobs=2)
        launcher.setup(hydra_context=context, task_function=lambda cfg: None, config=master)
        validated = context.config_loader.load_sweep_config(master, ["repeat=1"])  # as the sweeper validates
        assert context.config_loader is not loader and launcher.hydra_context.config_loader is loader
        handed = launcher._context(["repeat=1"]).config_loader
        assert handed is not loader
        job = handed.load_sweep_config(master, ["repeat=1"])
        fresh = loader.load_sweep_config(master, ["repeat=1"])
        assert OmegaConf.to_yaml(job) == OmegaConf.to_yaml(fresh) == OmegaConf.to_yaml(validated)
        assert job.repeat == 1 and OmegaConf.is_struct(job) == OmegaConf.is_struct(fresh)
        assert launcher._context(["repeat=1"]).config_loader is loader  # handed over once
        assert launcher._context(["repeat=2"]).config_loader is loader  # never composed in the main process
