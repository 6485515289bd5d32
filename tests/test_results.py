"""The metrics.json contract."""

import math

import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.results import deterministic_part, is_wall_clock, read_metrics, validate_metrics, write_metrics


def test_round_trip_plain_types(tmp_path) -> None:
    m = {"success": True, "n": 3, "x": np.float32(0.5), "name": "imu", "wall_s": 1.25}
    write_metrics(tmp_path, m)
    back = read_metrics(tmp_path)
    assert back == {"success": True, "n": 3, "x": 0.5, "name": "imu", "wall_s": 1.25}
    assert type(back["x"]) is float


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
