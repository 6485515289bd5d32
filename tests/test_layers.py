"""The architecture's promises: one direction of flow (lint-imports runs in `make test`), the episode
loop written once, a light cache CLI, small control modules and content hashes that do not depend on
where the checkout lies or how many workers compute."""

import json
import re
import subprocess
import sys

import pytest
from omegaconf import OmegaConf

from pipeline.baselines.ppo import PolicyStore
from pipeline.kinematics.dataset import DataSpec
from pipeline.kinematics.weights import ModelStore
from pipeline.tracking.mlflow import config_hash
from tests.conftest import REPO
from tests.test_sim import config


def dataset_hash(cfg) -> str:
    return DataSpec.from_config(cfg).hash


def model_hash(cfg) -> str:
    return ModelStore.from_config(cfg).hash


def policy_hash(cfg) -> str:
    return PolicyStore.from_config(cfg).hash


HASHES = (dataset_hash, model_hash, policy_hash, config_hash)


def test_the_cache_cli_imports_no_solver_model_or_simulator(tmp_path) -> None:
    code = ("import runpy, sys, json; sys.argv = ['cache', '--dir', sys.argv[1], 'list']\n"
            "try:\n    runpy.run_module('pipeline.adapt.cache', run_name='__main__')\n"
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "print(json.dumps(sorted(m for m in ('casadi', 'torch', 'pybullet', 'mlflow') if m in sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1]) == []


def test_no_module_imports_one_that_imports_it_back() -> None:
    """The layers contract orders packages; inside a package, too, imports run one way (a lazy import
    inside a function counts: grimp reads them all)."""
    import grimp

    graph = grimp.build_graph("pipeline", cache_dir=None)
    circles = [(a, b) for a in sorted(graph.modules) for b in sorted(graph.find_modules_directly_imported_by(a))
               if graph.chain_exists(importer=b, imported=a)]
    assert circles == []


# Modules below stages/ whose functions take a DictConfig besides from_config constructors, by their nature:
# Hydra's callbacks (Hydra hands them the config), the config checks, and the content hashes of the config
# (``content_hash``, ``config_hash``). MLflow runs themselves take a ``TrackingSpec`` and a ``JobRecord``.
TAKE_THE_CONFIG = {"checks.py", "tracking/callbacks.py", "tracking/content.py", "tracking/mlflow.py"}


def test_below_the_stages_only_from_config_reads_the_config() -> None:
    """The NMPC, the adaptive controller and its LLM, the simulator, the robot, the terrains, the gym env, the
    kinematics' data, network and store, and PPO are built from typed specs (``control/specs.py``,
    ``adapt/specs.py``, ``sim/specs.py``, ``DataSpec``, ``NetworkSpec``, ``ModelStore``, ``PpoSpec``): a
    DictConfig reaches them only through a ``from_config``."""
    import ast

    root, readers = REPO / "pipeline", set()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel.startswith(("stages/", "bench/")) or rel in ("__main__.py", "app.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name != "from_config":
                args = [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]
                if any(a.annotation is not None and "DictConfig" in ast.unparse(a.annotation) for a in args):
                    readers.add(rel)
    assert readers == TAKE_THE_CONFIG


def test_the_episode_loop_is_written_once() -> None:
    loops = [str(p.relative_to(REPO)) for p in [*(REPO / "pipeline").rglob("*.py"), *(REPO / "tests").glob("*.py")]
             if re.search(r"while not (\w+\.)?done\b", p.read_text())]
    assert loops == ["pipeline/sim/loop.py"]


def test_every_control_module_is_under_400_lines() -> None:
    sizes = {p.name: len(p.read_text().splitlines()) for p in (REPO / "pipeline" / "control").glob("*.py")}
    assert sizes and max(sizes.values()) < 400, sizes


@pytest.mark.parametrize("digest", HASHES, ids=lambda f: f.__name__)
def test_moving_the_checkout_or_changing_workers_keeps_the_hash(digest) -> None:
    here = digest(config())
    assert digest(config("paths.root=/somewhere/else/lgnmpc")) == here
    assert digest(config("data.workers=1", "model.train.threads=1")) == here
    assert digest(config("seed=1")) != here  # it does hash what determines the result


def test_the_papers_learned_model_keeps_its_hash_and_each_flipper_mode_has_its_own() -> None:
    """The hybrid flipper modes (``model.flippers``) came after the committed models: ``learned`` must
    hash as before (its servo limits are the robot's, hashed there), each other mode apart."""
    learned = model_hash(config("model.flippers=learned"))
    before = config("model.flippers=learned")
    OmegaConf.set_struct(before, False)
    del before.model["flippers"], before.model["flipper_limits"]  # the model config as it was
    assert learned == model_hash(before)
    modes = {mode: model_hash(config(f"model.flippers={mode}")) for mode in ("kinematic", "residual")}
    assert len({learned, *modes.values()}) == 3
    assert model_hash(config("model.flippers=kinematic", "robot.limits.flipper_rate=0.8")) != modes["kinematic"]


_COUNT_COMPOSES = """
import sys
from hydra._internal.hydra import Hydra
calls = []
compose = Hydra.compose_config
def counted(self, *args, **kwargs):
    calls.append(1)
    return compose(self, *args, **kwargs)
Hydra.compose_config = counted
sys.argv = ["lgnmpc", *sys.argv[1:]]
from pipeline.__main__ import main
try:
    main()
finally:
    print("composed", len(calls))
"""


@pytest.mark.parametrize(("extra", "composes"), [((), 1), (("+experiment=smoke",), 2)], ids=["plain", "experiment"])
def test_a_single_run_composes_its_config_once_unless_an_experiment_may_set_the_mode(tmp_path, mlflow_db, extra,
                                                                                     composes) -> None:
    """Hydra composes once more only to read hydra.mode; an experiment may set it (compare is a multirun
    without -m), so only then is that second composition kept."""
    args = ["stage=control", "controller=geometric", "terrain=flat", "sim.timeout_s=0.3", *extra,
            f"hydra.run.dir={tmp_path / 'run'}", f"tracking.mlflow.uri={mlflow_db}"]
    proc = subprocess.run([sys.executable, "-c", _COUNT_COMPOSES, *args], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines()[-1] == f"composed {composes}"


def test_an_episode_imports_only_what_its_controller_needs(trained_weights) -> None:
    """A geometric episode loads neither torch, CasADi nor pandas; the NMPC adds CasADi but not torch (its f_θ is
    generated C from weights.npz); MLflow waits for the tracking set-up."""
    code = ("import json, sys\nfrom hydra import compose, initialize_config_dir\nfrom pipeline import CONF_DIR\n"
            "from pipeline.stages.episode import make_controller\n"
            "heavy = lambda: sorted(m for m in ('torch', 'casadi', 'pandas', 'mlflow') if m in sys.modules)\n"
            "with initialize_config_dir(version_base='1.3', config_dir=str(CONF_DIR)):\n"
            "    make_controller(compose('config', overrides=['controller=geometric']))\n"
            "    geometric = heavy()\n"
            "    nmpc = ['controller=nmpc_fixed', 'model.weights=' + sys.argv[1]]\n"
            "    make_controller(compose('config', overrides=nmpc))\n"
            "print(json.dumps([geometric, heavy()]))")
    proc = subprocess.run([sys.executable, "-c", code, str(trained_weights)], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.splitlines()[-1]) == [[], ["casadi"]]
