"""Interrupts, faults and bad input (docs/stages.md's "Errors", docs/tracking.md): a signal ends a run KILLED
in one line, bad values end before any run opens, naming their key, a key-shaped value is refused
without being persisted."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, error_lines, mlflow_runs, run_cli

LONG = ("stage=control", "controller=geometric", "terrain=flat", "terrain.goal_x=100", "sim.timeout_s=300")


def _interruptible() -> None:
    """In the child before exec: Ctrl-C's default disposition, whatever the test runner inherited (a shell
    starts background jobs with SIGINT ignored, and Python then installs no KeyboardInterrupt handler)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _statuses(db: Path) -> list[str]:
    if not db.exists():
        return []
    with sqlite3.connect(db) as con:
        try:
            return [s for (s,) in con.execute("select status from runs")]
        except sqlite3.OperationalError:  # the schema is not there yet
            return []


def _start(tmp_path: Path, *overrides: str) -> tuple[subprocess.Popen, Path]:
    db = tmp_path / "mlflow.db"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *overrides, f"tracking.mlflow.uri=sqlite:///{db}",
                             f"hydra.run.dir={tmp_path / 'run'}"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_interruptible)
    deadline = time.monotonic() + 120
    while "RUNNING" not in _statuses(db) or not (tmp_path / "run" / "episode.rrd").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.5)
    time.sleep(2)  # inside the episode loop
    return proc, db


@pytest.mark.parametrize(("sig", "code", "words"), [(signal.SIGTERM, 143, "terminated (SIGTERM)"),
                                                     (signal.SIGINT, 130, "interrupted (Ctrl-C)")])
def test_a_signal_ends_the_run_killed_in_one_line(tmp_path, sig, code, words) -> None:
    proc, db = _start(tmp_path, *LONG)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code
    lines = [line for line in stderr.splitlines() if line.strip() and "%|" not in line and "it/s" not in line]
    assert [line for line in lines if line.startswith("error:")] == [f"error: {words}; the run is marked KILLED"]
    assert "Traceback" not in stderr
    assert _statuses(db) == ["KILLED"]


BAD_VALUES = [
    ("terrain.riser=abc", "terrain.riser='abc': expected a number"),
    ("seed=-1", "seed=-1: must be ≥ 0"),
    ("sim.control_dt=0", "sim.control_dt=0: must be > 0"),
    ("controller.horizon=0", "controller.horizon=0: must be in [1, 200]"),
    ("controller.solver.qp=foo", "controller.solver.qp='foo': one of daqp"),
    ("llm.timeout_s=-1", "llm.timeout_s=-1: must be > 0"),
    ("repeat=-3", "repeat=-3: must be ≥ 0"),
    ("data.samples=-5", "data.samples=-5: must be > 0"),
    ("sim.heightmap.resolution=0.1", "sim.heightmap.resolution=0.1: must be ≤ sim.sensing.d_m=0.0625"),
]


@pytest.mark.parametrize(("override", "message"), BAD_VALUES)
def test_a_bad_value_is_one_message_naming_its_key(override, message) -> None:
    """The family in-process (``stages.check_job`` on the composed config, as the job runner calls it first)."""
    from pipeline.errors import ConfigError, one_line
    from pipeline.stages import check_job
    from tests.test_sim import config

    with pytest.raises(ConfigError) as err:
        check_job(config("stage=control", "controller=nmpc_fixed", override))
    assert one_line(err.value).startswith(message)


def test_a_bad_value_ends_the_cli_in_one_line_before_any_run(tmp_path, mlflow_db) -> None:
    """One case of the family through the CLI: exit 2, one line, no Hydra banner, no MLflow run."""
    override, message = BAD_VALUES[0]
    proc = run_cli("stage=control", "controller=nmpc_fixed", override, mlflow_uri=mlflow_db, out_dir=tmp_path / "o")
    assert proc.returncode == 2, proc.stderr[-2000:]
    [line] = [line for line in proc.stderr.splitlines() if line.strip()]
    assert line.startswith(f"error: {message}")
    assert "Error executing job" not in proc.stderr and "Traceback" not in proc.stdout + proc.stderr
    assert not [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(tmp_path / "o")]


def test_a_key_pasted_as_the_variable_name_is_refused_and_never_written(tmp_path, mlflow_db) -> None:
    secret = "sk-PASTED-by-mistake-0123456789abcdef"
    proc = run_cli("stage=control", f"llm.api_key_env={secret}", mlflow_uri=mlflow_db, out_dir=tmp_path / "o")
    assert proc.returncode == 2 and len(error_lines(proc)) == 1 and "shaped like an API key" in proc.stderr
    assert secret not in proc.stdout + proc.stderr
    assert not (tmp_path / "o").exists()  # Hydra never started: no .hydra/, no log, no MLflow run
    assert not [r for r in mlflow_runs(mlflow_db) if secret in str(r.data.params) + str(r.data.tags)]


def test_a_failing_single_run_prints_no_hydra_banner_and_keeps_the_traceback_in_its_log(tmp_path, mlflow_db):
    proc = run_cli("stage=control", "controller=geometric", "terrain=flat", "terrain.goal_x=-5", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "o")
    assert proc.returncode == 2
    assert [line for line in proc.stderr.splitlines() if line.strip()] == error_lines(proc)
    assert "pybullet build time" not in proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout and "Traceback" in (tmp_path / "o" / "control.log").read_text()


def test_a_tracking_server_that_does_not_answer_fails_in_seconds_naming_it(tmp_path) -> None:
    """A server on 127.0.0.1 that accepts connections and never answers (the hang a dead host gives)."""
    import socket

    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(16)
        uri = f"http://127.0.0.1:{silent.getsockname()[1]}"
        t0 = time.monotonic()
        proc = run_cli("stage=control", "controller=geometric", "terrain=flat", mlflow_uri=uri, out_dir=tmp_path / "o",
                       timeout=110, env={"MLFLOW_HTTP_REQUEST_TIMEOUT": "2"})  # the environment's value wins
        elapsed = time.monotonic() - t0
    assert proc.returncode == 2 and elapsed < 30, (elapsed, proc.stderr[-1000:])
    [line] = error_lines(proc)
    assert line.startswith(f"error: tracking.mlflow.uri={uri}: the tracking store does not answer")


def test_an_http_tracking_store_gets_short_request_limits_by_default(monkeypatch) -> None:
    """MLflow's own defaults wait 120 s a request with 7 retries; ours fail a silent server in about 20 s."""
    from pipeline.tracking import mlflow as tracking

    for name in tracking.HTTP_LIMITS:
        monkeypatch.delenv(name, raising=False)
    tracking._client_for("http://127.0.0.1:9")  # a client only: nothing is sent until it is used
    assert {name: os.environ[name] for name in tracking.HTTP_LIMITS} == {
        "MLFLOW_HTTP_REQUEST_TIMEOUT": "10", "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1",
        "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1"}


@pytest.mark.parametrize("launcher", ["local_parallel", "basic"])
def test_ctrl_c_on_a_multirun_ends_the_parent_and_every_child_killed(tmp_path, launcher) -> None:
    """SIGINT to the whole process group, as a terminal sends it, while both jobs are inside their episodes."""
    db = tmp_path / "mlflow.db"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "-m", *LONG[:3], "terrain.goal_x=400",
                             "sim.timeout_s=1200", "seed=0,1", f"hydra/launcher={launcher}", f"tracking.mlflow.uri=sqlite:///{db}",
                             f"hydra.sweep.dir={tmp_path / 'sweep'}"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_interruptible)
    running = 3 if launcher == "local_parallel" else 2  # the parent and the jobs under way
    deadline = time.monotonic() + 180
    while _statuses(db).count("RUNNING") < running:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.5)
    time.sleep(3)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130
    assert "error: interrupted (Ctrl-C); the run is marked KILLED" in stderr and "Traceback" not in stderr
    assert _statuses(db) == ["KILLED"] * running


def test_a_run_left_running_by_sigkill_is_marked_killed_at_the_next_start(tmp_path) -> None:
    proc, db = _start(tmp_path, *LONG)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    assert _statuses(db) == ["RUNNING"]
    again = run_cli("stage=control", "controller=geometric", "terrain=flat", "sim.timeout_s=1",
                    mlflow_uri=f"sqlite:///{db}", out_dir=tmp_path / "again")
    assert again.returncode == 0, again.stderr[-2000:]
    runs = {r.data.tags["hydra.output_dir"]: r for r in mlflow_runs(f"sqlite:///{db}")}
    killed = runs[str(tmp_path / "run")]
    assert killed.info.status == "KILLED" and "gone" in killed.data.tags["killed_note"]
    assert runs[str(tmp_path / "again")].info.status == "FINISHED"


def test_datagen_runs_under_the_parallel_launcher(tmp_path) -> None:
    """Its process pool inside a joblib (loky) worker: the children must not inherit the 'loky' start method."""
    proc = subprocess.run([sys.executable, "-m", "pipeline", "-m", "stage=datagen", "+experiment=smoke",
                           "data.samples=300", "data.workers=1", "data.store=" + str(tmp_path / "store"), "seed=9,10",
                           "hydra/launcher=local_parallel", f"tracking.mlflow.uri=sqlite:///{tmp_path / 'm.db'}",
                           f"hydra.sweep.dir={tmp_path / 'sweep'}"], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(list((tmp_path / "store").glob("*.npz"))) == 2


def test_a_full_disk_leaves_no_partial_store_entry(tmp_path) -> None:
    """stage=datagen with its store on a 32 kB tmpfs (a mount namespace of its own): the write fails in one
    line naming the file, and the store holds nothing a later run could load."""
    store = tmp_path / "store"
    store.mkdir()
    cli = [sys.executable, "-m", "pipeline", "stage=datagen", "+experiment=smoke", "data.samples=300",
           f"data.store={store}", f"tracking.mlflow.uri=sqlite:///{tmp_path / 'm.db'}",
           f"hydra.run.dir={tmp_path / 'run'}"]
    listing = tmp_path / "store_after.txt"  # what the full tmpfs holds after the failure, listed inside the namespace
    script = (f'mount -t tmpfs -o size=32k tmpfs "{store}" || exit 99; "$@"; rc=$?; ls -A "{store}" > "{listing}"; '
              'exit $rc')
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", *cli], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    [line] = error_lines(proc)
    assert str(store) in line and "could not be written (No space left on device)" in line
    assert listing.read_text() == ""  # no partial dataset a later run could load, no temporary file
    assert (tmp_path / "run" / "dataset.npz").stat().st_size > 32_000  # the job folder (not full) has it whole


def _corrupt_weights(good: Path, how: str, out: Path) -> Path:
    import numpy as np

    data = good.read_bytes()
    if how == "truncated":
        out.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        out.write_bytes(b"")
    elif how == "random":
        out.write_bytes(np.random.default_rng(0).bytes(4096))
    else:
        arrays = dict(np.load(good))
        if how == "missing_key":
            arrays.pop("W_head")
        elif how == "wrong_shape":
            arrays["W0"] = arrays["W0"][:, :10]
        elif how == "nan":
            arrays["W1"][3, 4] = np.nan
        elif how == "zero_std":
            arrays["in_std"][2] = 0.0
        np.savez(out, **arrays)
    return out


@pytest.mark.parametrize("backend", ["compiled", "casadi"])
@pytest.mark.parametrize(("how", "says"), [("truncated", "not a readable weights file"),
                                           ("empty", "not a readable weights file"),
                                           ("random", "not a readable weights file"),
                                           ("missing_key", "no array 'W_head'"),
                                           ("wrong_shape", "'W0' has shape"), ("nan", "'W1' holds NaN or inf"),
                                           ("zero_std", "'in_std' holds 1 value(s) ≤ 0")])
def test_a_corrupt_model_file_is_one_message_naming_it(tmp_path, trained_weights, backend, how, says) -> None:
    """The family in-process: the NMPC as a job builds it, from a damaged weights.npz."""
    from pipeline.errors import InputError
    from pipeline.stages.episode import nmpc
    from tests.test_sim import config

    bad = _corrupt_weights(trained_weights, how, tmp_path / "weights.npz")
    cfg = config("controller=nmpc_fixed", "terrain=flat", f"model.weights={bad}", f"controller.solver.model={backend}",
                 f"controller.solver.build_dir={tmp_path / 'build'}")
    with pytest.raises(InputError) as err:
        nmpc(cfg)
    assert str(err.value).startswith(f"{bad}: ") and says in str(err.value)


def test_a_corrupt_model_file_ends_the_cli_in_one_line(tmp_path, trained_weights, mlflow_db) -> None:
    bad = _corrupt_weights(trained_weights, "nan", tmp_path / "weights.npz")
    proc = run_cli("stage=control", "controller=nmpc_fixed", "terrain=flat", f"model.weights={bad}",
                   mlflow_uri=mlflow_db, out_dir=tmp_path / "o")
    assert proc.returncode == 2, proc.stderr[-1500:]
    [line] = [line for line in proc.stderr.splitlines() if line.strip()]
    assert line.startswith(f"error: {bad}: ") and "'W1' holds NaN or inf" in line


def test_a_corrupt_policy_or_imu_log_is_one_line_naming_it(tmp_path, mlflow_db) -> None:
    policy = tmp_path / "ppo.zip"
    policy.write_bytes(b"PK\x03\x04 not really a zip")
    proc = run_cli("stage=control", "controller=ppo", "terrain=flat", f"controller.checkpoint={policy}",
                   "controller.trust_checkpoint=true", mlflow_uri=mlflow_db, out_dir=tmp_path / "a")
    assert proc.returncode == 2 and error_lines(proc)[0].startswith(f"error: {policy}: not a readable PPO policy")
    log = tmp_path / "imu.npz"
    import numpy as np

    np.savez_compressed(log, t=np.arange(2000) * 0.01, accel=np.zeros((2000, 3)), gyro=np.zeros((2000, 3)))
    log.write_bytes(log.read_bytes()[:-200])
    proc = run_cli("stage=imu", f"imu.log={log}", "imu.format=sim", mlflow_uri=mlflow_db, out_dir=tmp_path / "b")
    assert proc.returncode == 2, proc.stderr[-1500:]
    assert error_lines(proc)[0].startswith(f"error: {log}: not a readable simulator IMU log")


def test_imu_values_beyond_any_sensor_are_one_line_naming_the_log(tmp_path, mlflow_db) -> None:
    log = tmp_path / "wild.csv"
    rows = [f"{0.01 * i},{1e308 if i == 50 else 0.1},0.0,9.81,0.0,0.0,0.0" for i in range(200)]
    log.write_text("t,ax,ay,az,wx,wy,wz\n" + "\n".join(rows) + "\n")
    proc = run_cli("stage=imu", f"imu.log={log}", mlflow_uri=mlflow_db, out_dir=tmp_path / "o")
    assert proc.returncode == 2, proc.stderr[-1500:]
    [line] = error_lines(proc)
    assert line.startswith(f"error: {log}: 1 samples beyond any IMU's range")


def test_a_truncated_pcap_is_analysed_and_says_so(tmp_path, mlflow_db) -> None:
    from tests.conftest import imu_logs

    pcap = imu_logs() / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
    cut = tmp_path / pcap.name
    cut.write_bytes(pcap.read_bytes()[:-30])  # the capture ends inside its last record
    (tmp_path / "OS-1-128_v2.3.0_1024x10.json").write_bytes((pcap.parent / "OS-1-128_v2.3.0_1024x10.json").read_bytes())
    whole = run_cli("stage=imu", f"imu.log={pcap}", mlflow_uri=mlflow_db, out_dir=tmp_path / "whole")
    proc = run_cli("stage=imu", f"imu.log={cut}", mlflow_uri=mlflow_db, out_dir=tmp_path / "cut")
    assert whole.returncode == 0 and proc.returncode == 0, proc.stderr[-1500:]
    import json

    metrics = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert metrics["truncated_bytes"] > 0 and "is truncated" in (tmp_path / "cut" / "imu.log").read_text()
    assert json.loads((tmp_path / "whole" / "metrics.json").read_text())["truncated_bytes"] == 0


def test_generalize_with_an_unreached_height_writes_valid_json(tmp_path, mlflow_db) -> None:
    import json

    proc = run_cli("stage=generalize", "controller=geometric", "sim.timeout_s=4", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "o")
    assert proc.returncode == 0, proc.stderr[-1500:]

    def no_constants(name: str) -> None:
        raise AssertionError(f"per_height.json holds {name}, which is not JSON")

    rows = json.loads((tmp_path / "o" / "per_height.json").read_text(), parse_constant=no_constants)
    assert [r["reached"] for r in rows][-1] is False and rows[-1]["aggregate_physical"] is None
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["heights_passed"] == sum(r["passed"] for r in rows) < len(rows)
