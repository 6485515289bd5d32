"""MLflow parent/child runs for a multirun, crash status, and Rerun recordings."""

import json
import subprocess
from pathlib import Path

import numpy as np
import rerun as rr

from pipeline.tracking.rerun import entity_paths, recording
from tests.conftest import RERUN, error_lines, mlflow_runs, rerun_cli, run_cli

SMALL_BENCH = ["stage=bench", "+experiment=smoke", "bench.modules=[pipeline.results]", "bench.repeats=1"]


def test_joblib_multirun_makes_parent_and_children(tmp_path, mlflow_db) -> None:
    proc = run_cli("-m", *SMALL_BENCH, "hydra/launcher=local_parallel", "seed=0,1",
                   f"hydra.sweep.dir={tmp_path}", mlflow_uri=mlflow_db)
    assert proc.returncode == 0, proc.stderr
    runs = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.sweep_dir") == str(tmp_path)]
    assert len(runs) == 1
    parent = runs[0]
    assert parent.info.status == "FINISHED"
    children = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert sorted(r.data.params["seed"] for r in children) == ["0", "1"]
    for child in children:
        assert child.info.status == "FINISHED"
        out_dir = Path(child.data.tags["hydra.output_dir"])
        assert (out_dir / "metrics.json").exists()
        assert child.data.metrics["compose_repeats"] == 3
        artifact_dir = Path(child.info.artifact_uri.removeprefix("file://"))
        assert {"config.yaml", "overrides.yaml"} <= {p.name for p in (artifact_dir / "hydra").iterdir()}
        assert (artifact_dir / "metrics.json").exists()


def test_crashed_job_ends_failed_and_parent_too(tmp_path, mlflow_db) -> None:
    proc = run_cli("-m", *SMALL_BENCH, "bench.name=startup,no_such_bench", f"hydra.sweep.dir={tmp_path}",
                   mlflow_uri=mlflow_db)
    assert proc.returncode == 2
    [line] = error_lines(proc)
    assert "no_such_bench" in line
    runs = mlflow_runs(mlflow_db)
    parent = next(r for r in runs if r.data.tags.get("hydra.sweep_dir") == str(tmp_path))
    kids = {r.data.params["bench.name"]: r.info.status for r in runs
            if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id}
    assert kids == {"startup": "FINISHED", "no_such_bench": "FAILED"}
    assert parent.info.status == "FAILED"
    assert not [r for r in runs if r.info.status == "RUNNING"]


def test_rerun_recording_verifies_and_holds_entities(tmp_path) -> None:
    with recording(tmp_path, "episode", "lgnmpc") as rec:
        for i in range(20):
            rec.set_time("sim_time", duration=0.1 * i)
            rec.log("imu/pitch", rr.Scalars(np.sin(0.1 * i)))
        rec.log("world/terrain", rr.Boxes3D(half_sizes=[[1.0, 0.5, 0.1]]), static=True)
    path = tmp_path / "episode.rrd"
    verify = rerun_cli("rrd", "verify", path)
    assert verify.returncode == 0, verify.stderr
    assert {"/imu/pitch", "/world/terrain"} <= entity_paths(path)


def test_the_projects_rerun_cli_calls_collect_no_usage_data(tmp_path, monkeypatch) -> None:
    """The tests' ``rerun`` calls (``rerun_cli``: ``CI`` set) neither greet nor write an analytics config that
    is on; the same call without it does both, so this would see a Rerun release that stops honouring ``CI``."""
    with recording(tmp_path, "r", "lgnmpc") as rec:
        rec.log("x", rr.Scalars(1.0))
    config = tmp_path / "home" / ".config" / "rerun" / "analytics.json"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CONFIG_HOME", raising=False)
    monkeypatch.delenv("FORCE_RERUN_ANALYTICS", raising=False)
    proc = rerun_cli("rrd", "verify", tmp_path / "r.rrd")
    assert proc.returncode == 0 and "Welcome to Rerun" not in proc.stdout + proc.stderr
    assert not config.exists() or json.loads(config.read_text())["analytics_enabled"] is False
    monkeypatch.delenv("CI", raising=False)
    plain = subprocess.run(["unshare", "-rn", RERUN, "rrd", "verify", str(tmp_path / "r.rrd")], capture_output=True,
                           text=True)  # no network: nothing is sent
    assert "Welcome to Rerun" in plain.stdout + plain.stderr and json.loads(config.read_text())["analytics_enabled"]


def test_columns_send_each_entity_with_its_own_times_in_batches(tmp_path) -> None:
    """Per-cycle entities held and sent as columns: every row at its time, an entity logged on some cycles
    only at those cycles, a cycle's point cloud whole, sent every ``flush_rows`` cycles and at the end."""
    from collections import Counter

    from rerun.chunk import RrdReader

    from pipeline.tracking.rerun import Columns

    with recording(tmp_path, "c", "lgnmpc") as rec:
        cols = Columns(rec, flush_rows=3)
        for i in range(7):
            cols.set_time(0.1 * i)
            cols.scalar("state/x", float(i))
            cols.transform("world/robot/chassis", (float(i), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
            cols.points("world/lidar", np.full((i + 1, 3), float(i)), 0.01, (30, 144, 255))
            if i % 3 == 0:
                cols.text("nmpc/status", f"solved {i}")
        cols.send()
    chunks = [c for c in RrdReader(str(tmp_path / "c.rrd")).store().stream().to_chunks() if not c.is_static]
    rows, batches = Counter(), Counter()
    times: dict[str, list[int]] = {}
    for chunk in chunks:
        path = str(chunk.entity_path)
        rows[path] += chunk.num_rows
        batches[path] += 1
        times.setdefault(path, []).extend(chunk.to_record_batch().column("sim_time").cast("int64").to_pylist())
    assert rows["/state/x"] == rows["/world/robot/chassis"] == rows["/world/lidar"] == 7
    assert rows["/nmpc/status"] == 3 and sorted(times["/nmpc/status"]) == [0, 300_000_000, 600_000_000]
    assert sorted(times["/state/x"]) == [round(0.1 * i * 1e9) for i in range(7)]
    assert batches["/state/x"] == 3  # cycles 0–2, 3–5 and the last one
    assert {"/world/lidar", "/state/x"} <= entity_paths(tmp_path / "c.rrd")
