"""Every option of every config group composes with Hydra's compose API."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import pipeline  # noqa: F401  (registers the work_root resolver)
from pipeline import CONF_DIR, WORK_ROOT

CONF = CONF_DIR
REQUIRED = ["stage", "terrain", "robot", "model", "controller", "llm", "tracking", "bench"]
# groups used only inside other configs (a package path: /flipper_rules@controller.flipper_reference), with
# the overrides that select one of their options there
NESTED = {"flipper_rules": ("controller=nmpc_fixed", "flipper_rules@controller.flipper_reference")}
# experiment/: presets added with +experiment=… (test_experiment_preset_composes), not a default to override
GROUPS = sorted(p.name for p in CONF.iterdir() if p.is_dir() and p.name not in ("hydra", "experiment", *NESTED))


def _options(folder: Path) -> list[str]:
    return sorted(p.stem for p in folder.glob("*.yaml"))


CASES = [(g, o) for g in GROUPS for o in _options(CONF / g)]


@pytest.mark.parametrize(("group", "option"), CASES)
def test_group_option_composes(group: str, option: str) -> None:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("config", overrides=[f"{group}={option}"])
    OmegaConf.resolve(cfg)
    assert cfg[group] is not None


@pytest.mark.parametrize(("group", "option"), [(g, o) for g in NESTED for o in _options(CONF / g)])
def test_nested_group_option_composes(group: str, option: str) -> None:
    selector, package = NESTED[group]
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("config", overrides=[selector, f"{package}={option}"])
    OmegaConf.resolve(cfg)
    assert OmegaConf.select(cfg, package.split("@")[1]) is not None


def test_every_group_has_options() -> None:
    assert set(REQUIRED) <= set(GROUPS)
    for g in [*GROUPS, "hydra/launcher"]:
        assert _options(CONF / g), f"conf/{g} is empty"


# launchers whose plugin is an optional extra (docs/cluster.md, "Beyond one machine"): without it, composing one fails
OPTIONAL_PLUGIN = {"ray_cluster": "hydra_plugins.hydra_ray_launcher"}


@pytest.mark.parametrize("option", [*_options(CONF / "hydra" / "launcher"), "basic", "joblib"])
def test_launcher_composes(option: str) -> None:
    import importlib.util

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        def composed():
            return compose("config", overrides=[f"hydra/launcher={option}"], return_hydra_config=True)

        if option in OPTIONAL_PLUGIN and importlib.util.find_spec(OPTIONAL_PLUGIN[option]) is None:
            with pytest.raises(Exception, match="hydra/launcher/ray"):
                composed()
            return
        cfg = composed()
    assert cfg.hydra.launcher._target_.startswith(("hydra", "hydra_plugins"))


@pytest.mark.parametrize("preset", _options(CONF_DIR / "experiment"))
def test_experiment_preset_composes(preset: str) -> None:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("config", overrides=[f"+experiment={preset}"])
    OmegaConf.resolve(cfg)


def test_paths_are_absolute() -> None:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("config")
    assert Path(cfg.paths.root) == WORK_ROOT
    assert Path(cfg.tracking.mlflow.local_dir).is_absolute()
