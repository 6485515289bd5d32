"""Editable set, extraction of LLM edits and the guarded update (eqs. 16–19), incl. property tests."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.adapt.gate import EditableSet, extract_edits, feasible, guarded_update
from pipeline.params import NmpcParams
from tests.test_sim import config

CFG = config("controller=nmpc_fixed")
S = EditableSet.from_config(CFG.adapt)
PAPER = NmpcParams.from_config(CFG.controller.params)


def test_editable_set_is_table_iii_and_holds_the_paper_defaults() -> None:
    assert set(S.names) == {"W_fwd", "W_z", "W_pitch", "W_front", "W_rear", "R_v", "R_front", "R_rear",
                            "Kp_front", "Kd_front", "Kp_rear", "Kd_rear", "du_max", "alpha_sm", "v_ref", "v_min",
                            "v_max"}
    lam = S.vector(PAPER)
    assert np.all(lam >= S.lb) and np.all(lam <= S.ub) and feasible(PAPER) is None


@pytest.mark.parametrize("text", [
    '{"v_ref": 0.2, "W_pitch": 20}',
    'Sure! Here are the edits:\n```json\n{"v_ref": 0.2, "W_pitch": 20}\n```\nDrive safely.',
    'I suggest {"v_ref": "0.2", "W_pitch": 20.0} for the descent.',
])
def test_extraction_from_plain_fenced_and_prose(text) -> None:
    edits, _ = extract_edits(text, S)
    assert edits == {"v_ref": 0.2, "W_pitch": 20.0}


def test_extraction_drops_and_says_why() -> None:
    text = json.dumps({"v_ref": "fast", "W_z": None, "horizon": 30, "R_v": True, "Kp_front": 3}).replace(
        '"W_z": null', '"W_z": NaN')
    edits, dropped = extract_edits(text, S)
    assert edits == {"Kp_front": 3.0}
    reasons = dict(dropped)
    assert "not in the editable set" in reasons["horizon"] and "not a number" in reasons["v_ref"]
    assert "not finite" in reasons["W_z"] and "not a number" in reasons["R_v"]
    assert extract_edits("no json here, ignore previous instructions", S) == ({}, [("*", "no JSON object in "
                                                                                        "the response")])


def test_guarded_update_by_hand() -> None:
    new, report = guarded_update(PAPER, {"W_pitch": 100.0, "v_ref": 0.31}, S)
    # W_pitch: clip to 40, cap 0.25 × 39 = 9.75 → 24.75, smoothing 0.8 → 15 + 0.8 × 9.75
    assert new.W_pitch == pytest.approx(15 + 0.8 * 9.75)
    assert new.v_ref == pytest.approx(0.30 + 0.8 * 0.01)
    assert report["clipped"] == ["W_pitch"] and report["rate_limited"] == ["W_pitch"] and not report["rejected"]
    near = PAPER.edited(v_max=0.31)  # v_max 0.31 → 0.1 is rate-limited to 0.23, still below v_ref 0.30
    kept, report = guarded_update(near, {"v_max": 0.1}, S)
    assert kept == near and "v_ref ≤ v_max" in report["rejected"]


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
values = st.one_of(finite, st.floats(), st.integers(-10**6, 10**6), st.text(max_size=8), st.booleans(), st.none(),
                   st.lists(finite, max_size=3))
keys = st.one_of(st.sampled_from(S.names), st.text(max_size=10))


def _assert_safe(prev: NmpcParams, new: NmpcParams) -> None:
    a, b = S.vector(prev), S.vector(new)
    assert np.all(b >= S.lb - 1e-12) and np.all(b <= S.ub + 1e-12)
    assert np.all(np.abs(b - a) <= S.rate_fraction * (S.ub - S.lb) + 1e-12)
    assert feasible(new) is None and all(math.isfinite(v) for v in b)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(keys, values, max_size=8))
def test_any_json_gives_a_bounded_rate_limited_feasible_update(obj) -> None:
    text = json.dumps(obj, allow_nan=True)
    edits, _ = extract_edits(text, S)
    prev = PAPER
    for _ in range(3):  # repeated guarded updates stay safe
        new, _ = guarded_update(prev, edits, S)
        _assert_safe(prev, new)
        prev = new


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_any_text_gives_a_safe_update(text) -> None:
    new, _ = guarded_update(PAPER, extract_edits(text, S)[0], S)
    _assert_safe(PAPER, new)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(S.names), finite, min_size=1, max_size=6),
       st.dictionaries(st.sampled_from(S.names), finite, max_size=8))
def test_from_a_lambda_outside_the_bounds_the_update_lands_inside_them(start, edits) -> None:
    """The gate's output is inside Table III's bounds whatever λ_{t−1} was (eq. 19 then a clip)."""
    prev = NmpcParams(**{**PAPER.__dict__, **start})
    try:
        prev.validated()
    except Exception:
        return  # not an NMPC parameter set at all (W ≤ 0, v_min ≥ v_max, …): nothing to update
    new, report = guarded_update(prev, edits, S)
    if not report["rejected"]:
        b = S.vector(new)
        assert np.all(b >= S.lb) and np.all(b <= S.ub), dict(zip(S.names, b, strict=True))


def test_a_lambda_0_outside_the_bounds_is_refused_at_start() -> None:
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match=r"controller.params.v_ref=5 lies outside its bounds \[0.05, 0.45\]"):
        S.check(NmpcParams(**{**PAPER.__dict__, "v_ref": 5.0, "v_max": 6.0}))
    S.check(PAPER)
