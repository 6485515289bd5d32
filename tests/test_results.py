"""The job folder's formats: metrics.json, overrides in a table cell, the adaptation log, ledger row numbers,
canonical JSON."""

import math

import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.results import (
    Update,
    answer_counts,
    canonical_json,
    deterministic_part,
    headline_keys,
    is_wall_clock,
    join_overrides,
    ledger_numbers,
    llm_keys,
    override_values,
    read_ledger,
    read_metrics,
    read_updates,
    span,
    split_overrides,
    validate_metrics,
    write_metrics,
    write_text,
    write_updates,
)


def test_round_trip_plain_types(tmp_path) -> None:
    m = {"success": True, "n": 3, "x": np.float32(0.5), "name": "imu", "wall_s": 1.25}
    write_metrics(tmp_path, m)
    back = read_metrics(tmp_path)
    assert back == {"success": True, "n": 3, "x": 0.5, "name": "imu", "wall_s": 1.25}
    assert type(back["x"]) is float


def test_a_failed_write_leaves_the_previous_file_whole_and_no_temporary(tmp_path, monkeypatch) -> None:
    """A disk that fills half way through a summary: the old summary stays as it was, one error names the file."""
    path = write_text(tmp_path / "summary.json", '{"old": 1}\n')

    def half_then_full(self, text: str) -> int:
        with open(self, "w") as f:
            f.write(text[: len(text) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(type(path), "write_text", half_then_full)
    with pytest.raises(PipelineError, match=r"summary\.json: could not be written \(No space left on device\)"):
        write_text(path, '{"new": 2, "padding": "' + "x" * 100 + '"}\n')
    monkeypatch.undo()
    assert path.read_text() == '{"old": 1}\n' and sorted(f.name for f in tmp_path.iterdir()) == ["summary.json"]


@pytest.mark.parametrize("bad", [math.nan, math.inf, [1, 2], {"a": 1}, None])
def test_rejects_non_scalars_and_non_finite(bad) -> None:
    with pytest.raises(PipelineError, match="'k'"):
        validate_metrics({"k": bad})


def test_wall_clock_keys_are_left_out_of_determinism_checks() -> None:
    assert is_wall_clock("wall_cycle_ms") and is_wall_clock("imu.wall_analysis_s")
    assert not is_wall_clock("imu.residual_rms_g") and not is_wall_clock("wallet")
    assert deterministic_part({"wall_a": 1.0, "b": 2}) == {"b": 2}


def test_the_episode_split_divides_the_loop_and_counts_the_rest_as_overhead() -> None:
    from pipeline.bench.episode import split

    s = split({"before_job": 0.5, "tracking": 0.25, "build": 0.25, "loop": 4.0, "loop.controller": 1.0,
               "loop.recording": 0.5, "finish": 0.5, "earlier_jobs": 3})
    assert (s["loop_physics"], s["loop_controller"], s["loop_recording"]) == (2.5, 1.0, 0.5)
    assert (s["total"], s["overhead"], s["overhead_per_loop"], s["recording_share"]) == (5.5, 1.5, 0.375, 0.125)
    assert s["compose"] == s["imports"] == 0.0  # a phase a job did not have counts 0


# ----------------------------------------------------------------------------------- job-folder formats
@pytest.mark.parametrize("overrides", [
    ["controller.params.W_z=0.5", "controller.oracle_keys=[W_z,v_ref]", "+experiment=compare"],
    ["llm.instruction=go slow near the edge", "name='quoted'", 'x="double"', "back\\slash", "~tracking.rerun"],
    [],
])
def test_overrides_survive_a_table_cell(overrides) -> None:
    cell = join_overrides(overrides)
    assert split_overrides(cell) == overrides
    assert "\n" not in cell


def test_a_cell_of_plain_overrides_stays_readable_and_empty_cells_are_none() -> None:
    assert join_overrides(["a=1", "b=[x,y]"]) == "a=1 b=[x,y]"
    assert split_overrides(float("nan")) == [] and split_overrides("") == []
    assert split_overrides("a=1 name='unbalanced") == ["a=1", "name='unbalanced"]  # a plain-joined table's cell
    assert override_values(["a=1", "+b=x=y", "~c"]) == {"a": "1", "+b": "x=y", "~c": ""}


def test_an_adaptation_log_reads_back_as_the_updates_written(tmp_path) -> None:
    updates = [Update(0.0, 0, "go", {"class": "flat"}, before={"v_ref": 0.3}, after={"v_ref": 0.3}),
               Update(4.2, 42, "climb slowly", {"class": "stairs_up"}, key="k1", response='{"v_ref": 0.2}',
                      edits={"v_ref": 0.2, "W_z": 9.0}, dropped=[("W_z", "outside its bounds")],
                      gate={"clipped": ["W_z"]}, before={"v_ref": 0.3, "W_z": 1.0}, after={"v_ref": 0.2, "W_z": 1.0}),
               Update(8.0, 80, "stop", {"class": "flat"}, key="k2", error="HTTP 503", before={"v_ref": 0.2},
                      after={"v_ref": 0.2})]
    write_updates(tmp_path, updates)
    assert read_updates(tmp_path) == updates
    assert llm_keys(tmp_path) == ["k1", "k2"]
    assert updates[1].changed == {"v_ref": 0.2}
    assert answer_counts(updates) == {"asked": 3, "valid": 0, "applied": 1, "rejected": 0, "dropped": 1,
                                      "errors": 1}
    assert read_updates(tmp_path / "no-such-job") == []


def test_ledger_rows_are_found_by_their_columns() -> None:
    rows = [{"section": "comparison", "llm": "rules"}] * 3 + [{"section": "generalization", "llm": "rules"},
                                                              {"section": "regulators", "llm": "smollm2"}]
    assert span(ledger_numbers(rows, section="comparison")) == "1–3"
    assert span(ledger_numbers(rows, section="regulators", llm="smollm2")) == "5"
    assert span(ledger_numbers(rows, section="sweep")) == "" and span([2, 4]) == "2, 4"


def test_the_control_stage_headline_names_metrics_an_episode_writes() -> None:
    """Every headline pattern of ``stage=control`` matches a metric of the golden's episodes (all controllers)."""
    import yaml

    from tests.conftest import REPO

    patterns = yaml.safe_load((REPO / "conf/stage/control.yaml").read_text())["headline"]
    keys = list(read_ledger(REPO / "tests/golden/runs.csv")[0])
    assert [p for p in patterns if not headline_keys(keys, [p])] == []


def test_canonical_json_has_one_spelling_per_value() -> None:
    assert canonical_json({"b": 1.0, "a": [np.float64(2.5), np.int64(3)]}) == canonical_json({"a": [2.5, 3], "b": 1})
    with pytest.raises(ValueError, match=r"value\.x: nan"):
        canonical_json({"x": math.nan})
    assert canonical_json({"x": -math.inf, "y": 1.0}, normalise=False) == '{"x":-Infinity,"y":1.0}'
