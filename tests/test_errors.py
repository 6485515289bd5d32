"""Bad input ends in one line naming the cause, with no MLflow run left ACTIVE."""

import pytest

from tests.conftest import error_lines, mlflow_runs, run_cli


def _assert_nothing_running(uri: str) -> None:
    assert not [r.info.run_name for r in mlflow_runs(uri) if r.info.status == "RUNNING"]


@pytest.mark.parametrize(
    ("overrides", "names"),
    [
        (["stage=bench", "no_such_key=1"], "no_such_key"),
        (["stage=bench", "terrain=no_such_terrain"], "terrain/no_such_terrain"),
        (["--config-name", "no_such_config"], "no_such_config"),
        (["stage=no_such_stage"], "stage/no_such_stage"),
    ],
)
def test_bad_config_is_one_line(tmp_path, mlflow_db, overrides, names) -> None:
    proc = run_cli(*overrides, mlflow_uri=mlflow_db, out_dir=tmp_path / "out")
    assert proc.returncode == 2
    [line] = error_lines(proc)
    assert names in line
    assert "Traceback" not in proc.stderr
    _assert_nothing_running(mlflow_db)


def test_unwritable_output_dir(tmp_path, mlflow_db) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    proc = run_cli("stage=bench", "+experiment=smoke", mlflow_uri=mlflow_db, out_dir=blocker / "out")
    assert proc.returncode == 2
    [line] = error_lines(proc)
    assert str(blocker) in line
    _assert_nothing_running(mlflow_db)


def test_stage_error_marks_run_failed(tmp_path, mlflow_db) -> None:
    out = tmp_path / "out"
    proc = run_cli("stage=bench", "bench.name=no_such_bench", mlflow_uri=mlflow_db, out_dir=out)
    assert proc.returncode == 2
    [line] = error_lines(proc)
    assert "bench='no_such_bench'" in line
    [run] = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(out)]
    assert run.info.status == "FAILED"
    assert "no_such_bench" in run.data.tags["error"]
    assert "no_such_bench" in (out / "bench.log").read_text()  # traceback kept in the job log
