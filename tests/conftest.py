"""Shared test helpers: run the real CLI in a subprocess against a throw-away MLflow database."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import pipeline  # noqa: F401 — first: it pins the math libraries' code paths before NumPy loads

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PIPELINE_SHARED", REPO.parent / "shared"))


def imu_logs() -> Path:
    """The real IMU recordings (``../shared/data/imu``, or ``$PIPELINE_SHARED/data/imu``); a test that reads
    them fails in one line saying where it looked, when they are missing."""
    folder = SHARED / "data" / "imu"
    if not folder.is_dir():
        pytest.fail(f"{folder} is missing: this test reads the real IMU logs of the project's shared folder; "
                    "put it beside the checkout (../shared) or set PIPELINE_SHARED to it", pytrace=False)
    return folder


# What a run stores, logs and caches inside the checkout (the git-ignored stores, the LLM cache and its
# committed records): every test works in a root or store of its own, so the session fails if any of them
# changed. (.build/ is left out: compiled f_θ libraries, named by what they are built from, like __pycache__.)
CHECKOUT_STORES = (".datasets", ".models", ".mlflow", "mlruns", "outputs", "multirun", "cache")
_STORES = pytest.StashKey[dict[str, tuple[int, int]]]()


def _stores_fingerprint() -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(REPO)): (st.st_size, st.st_mtime_ns) for name in CHECKOUT_STORES
            for p in (REPO / name).rglob("*") if p.is_file() and (st := p.stat())}


def pytest_sessionstart(session) -> None:
    if not hasattr(session.config, "workerinput"):  # once, in the xdist controller (or the only process)
        session.config.stash[_STORES] = _stores_fingerprint()


def pytest_sessionfinish(session) -> None:
    before = session.config.stash.get(_STORES, None)
    if before is None or session.exitstatus not in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED):
        return
    after = _stores_fingerprint()
    if changed := sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k)):
        print(f"\nerror: the tests wrote into the checkout's stores ({len(changed)} file(s), e.g. "
              f"{', '.join(changed[:3])}); a test must use a root or store of its own", file=sys.stderr)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_collection_modifyitems(items: list) -> None:
    """The long tests first, longest first (their ``seconds``, as measured in CI): handed out one at a time
    (``--maxschedchunk 1``), they spread over both workers instead of leaving one to finish the last alone."""
    def expected(item) -> float:
        mark = item.get_closest_marker("long")
        return -mark.kwargs["seconds"] if mark else 0.0

    items.sort(key=expected)


@pytest.fixture(scope="session")
def mlflow_db(tmp_path_factory) -> str:
    """One SQLite tracking database for the session (schema creation costs seconds)."""
    return f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"


def run_cli(*overrides: str, mlflow_uri: str, out_dir: Path | None = None, env: dict[str, str] | None = None,
            timeout: float = 600, prefix: list[str] | None = None) -> subprocess.CompletedProcess:
    """``python -m pipeline`` with ``overrides`` (behind ``prefix``, e.g. ``unshare -rn``)."""
    args = [*(prefix or []), sys.executable, "-m", "pipeline", *overrides, f"tracking.mlflow.uri={mlflow_uri}"]
    if out_dir is not None:
        args.append(f"hydra.run.dir={out_dir}")
    full_env = {**os.environ, **(env or {})}
    full_env.pop("HYDRA_FULL_ERROR", None)
    return subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=full_env)


def mlflow_runs(uri: str) -> list:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("lgnmpc")
    return [] if exp is None else client.search_runs([exp.experiment_id], max_results=10000)


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.startswith("error:")]


NETGUARD = REPO / "tests" / "netguard"
RERUN = Path(sys.executable).with_name("rerun")


def rerun_cli(*args: object) -> subprocess.CompletedProcess:
    """The ``rerun`` CLI without network (``unshare -rn``; CI set: its usage analytics stay off)."""
    return subprocess.run(["unshare", "-rn", RERUN, *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "CI": "1"})


def layout_gaps(rrd: Path) -> tuple[set[str], set[str]]:
    """The recording's blueprint against what it holds: (views whose origin holds no logged entity, logged
    entities no view's origin holds). Both empty: no panel of the layout is blank, no series is unseen."""
    from pipeline.tracking.rerun import blueprint_views, entity_paths

    views, entities = blueprint_views(rrd), entity_paths(rrd)

    def under(entity: str, origin: str) -> bool:
        return entity == origin or entity.startswith(origin.rstrip("/") + "/")

    empty = {name for name, origin in views.items() if not any(under(e, origin) for e in entities)}
    unseen = {e for e in entities if not any(under(e, origin) for origin in views.values())}
    return empty, unseen


def same_recording(a: Path, b: Path) -> bool:
    """``rerun rrd compare`` of two recordings without their ``/wall/*`` entities (wall-clock solve times)."""
    for path in (a, b):
        assert rerun_cli("rrd", "filter", "--drop-entity", "/wall/nmpc_solve_ms", "-o", path.with_suffix(".nowall.rrd"),
                         path).returncode == 0
    proc = rerun_cli("rrd", "compare", a.with_suffix(".nowall.rrd"), b.with_suffix(".nowall.rrd"))
    return proc.returncode == 0


def offline_env(log: Path | None = None) -> dict[str, str]:
    """Environment for a CLI subprocess that must not touch the network (see tests/netguard); with
    ``log``, every attempt is also written there."""
    env = {"PYTHONPATH": os.pathsep.join(filter(None, [str(NETGUARD), os.environ.get("PYTHONPATH", "")]))}
    return env | ({"NETGUARD_LOG": str(log)} if log is not None else {})


@pytest.fixture
def no_network(monkeypatch):
    """In-process socket guard: any IPv4/IPv6 connection attempt fails, and the test with it."""
    import socket

    attempts: list = []
    connect = socket.socket.connect

    def guarded(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6):
            attempts.append(address)
            raise OSError(f"network attempt to {address!r} under no_network")
        return connect(self, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)
    monkeypatch.setattr(socket.socket, "connect_ex", guarded)
    yield attempts
    assert not attempts, f"network attempts: {attempts}"


def shared_dir(tmp_path_factory, worker_id: str) -> Path:
    """A folder every pytest-xdist worker of this session sees (the workers' base temp's parent)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if worker_id != "master" else base


# The session's small model does not climb the block; 20 s of its episode show what the closed-loop tests check
SHORT_EPISODE = "sim.timeout_s=20"


@pytest.fixture(scope="session")
def trained_weights(tmp_path_factory, worker_id) -> Path:
    """A small f_θ trained on block episodes (600 samples, seconds): weights.npz for closed loops. Built once
    per session: the first worker to ask builds it under a file lock, the others wait and read it."""
    from filelock import FileLock

    out = shared_dir(tmp_path_factory, worker_id) / "trained_model"
    with FileLock(str(out) + ".lock"):
        if not (out / "weights.npz").exists():
            _train_small_model(out)
    return out / "weights.npz"


def _train_small_model(out: Path) -> None:
    from pipeline.kinematics.model import export
    from pipeline.kinematics.training import NetworkSpec, train
    from pipeline.results import replace_dir
    from pipeline.stages.datagen import generate
    from tests.test_sim import config

    cfg = config("controller=nmpc_fixed", "terrain=block", "data.samples=600", "data.max_episode_s=15")
    tr, te = generate(cfg).train_validation()
    network = NetworkSpec.from_config(config("model.train.max_epochs=300", "model.train.lr=1e-3").model)
    model, result = train(network, tr, te, seed=0, loss_type=3)
    staging = out.with_name(out.name + ".staging")
    export(model, result["meta"], staging)
    replace_dir(staging, out)  # whole or not at all: a worker never reads a half-exported model
