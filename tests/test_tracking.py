"""MLflow parent/child runs for a multirun, crash status, and Rerun recordings."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import rerun as rr

from pipeline.tracking.rerun import entity_paths, recording
from tests.conftest import REPO, error_lines, mlflow_runs, run_cli

SMALL_BENCH = ["stage=bench", "+experiment=smoke", "bench.modules=[pipeline.results]"]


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
    verify = subprocess.run([Path(sys.executable).parent / "rerun", "rrd", "verify", str(path)],
                            capture_output=True, text=True, cwd=REPO)
    assert verify.returncode == 0, verify.stderr
    assert {"/imu/pitch", "/world/terrain"} <= entity_paths(path)
