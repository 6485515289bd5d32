"""The architecture's promises: one direction of flow (lint-imports runs in `make test`), the episode
loop written once, a light cache CLI, small control modules and content hashes that do not depend on
where the checkout lies or how many workers compute."""

import json
import re
import subprocess
import sys

import pytest

from pipeline.baselines.ppo import policy_hash
from pipeline.kinematics.dataset import dataset_hash
from pipeline.kinematics.model import model_hash
from pipeline.tracking.mlflow import config_hash
from tests.conftest import REPO
from tests.test_sim import config

HASHES = (dataset_hash, model_hash, policy_hash, config_hash)


def test_the_cache_cli_imports_no_solver_model_or_simulator(tmp_path) -> None:
    code = ("import runpy, sys, json; sys.argv = ['cache', '--dir', sys.argv[1], 'list']\n"
            "try:\n    runpy.run_module('pipeline.adapt.cache', run_name='__main__')\n"
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "print(json.dumps(sorted(m for m in ('casadi', 'torch', 'pybullet', 'mlflow') if m in sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1]) == []


def test_the_episode_loop_is_written_once() -> None:
    loops = [str(p.relative_to(REPO)) for p in [*(REPO / "pipeline").rglob("*.py"), *(REPO / "tests").glob("*.py")]
             if re.search(r"while not \w+\.done", p.read_text())]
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
