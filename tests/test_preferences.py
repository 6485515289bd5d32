"""An operator preference in the closed loop: the guidance that carries it and the paired contrasts that read it."""

import numpy as np
import pandas as pd
import pytest

from pipeline.adapt.specs import GuidanceSpec
from pipeline.errors import ConfigError
from pipeline.metrics.comparison import preference_contrasts
from pipeline.metrics.penalties import INDICATORS
from tests.test_sim import config

CFG = config("controller=nmpc_adaptive")
SCALES = dict(CFG.compare.scales)


def test_a_preference_follows_every_class_instruction_and_an_unknown_one_is_named() -> None:
    plain = GuidanceSpec.from_config(CFG.controller.guidance)
    hurried = GuidanceSpec.from_config(config("controller=nmpc_adaptive",
                                              "controller.guidance.preference=hurry").controller.guidance)
    words = CFG.controller.guidance.preferences.hurry
    assert all(hurried.on_class[c] == f"{plain.on_class[c]} {words}" for c in plain.on_class)
    with pytest.raises(ConfigError, match=r"controller.guidance.preference='slow': one of hurry, fragile"):
        GuidanceSpec.from_config(config("controller=nmpc_adaptive",
                                        "controller.guidance.preference=slow").controller.guidance)


def _runs(answerer: str, time_gap: float, shock_gap: float, rng: np.random.Generator) -> list[dict]:
    """Episodes of one answerer: under "fragile" the time is longer by ``time_gap`` and the shock indicators
    higher by ``shock_gap`` than under "hurry" (noise on every pair)."""
    rows = []
    for terrain in ("block", "stairs_up", "stairs_down"):
        for repeat in range(10):
            base = {k: 0.2 + 0.05 * rng.random() for k in INDICATORS}
            t = 20 + rng.random()
            for preference, dt, ds in (("hurry", 0.0, 0.0), ("fragile", time_gap, shock_gap)):
                noise = 0.01 * rng.standard_normal()
                rows.append({**base, "max_abs_ax": base["max_abs_ax"] + ds + noise,
                             "max_abs_az": base["max_abs_az"] + ds, "time_to_goal_s": t + dt + noise, "success": True,
                             "answerer": answerer, "preference": preference, "terrain": terrain, "repeat": repeat})
    return rows


def test_an_answerer_follows_only_when_time_falls_under_hurry_and_shock_under_fragile() -> None:
    rng = np.random.default_rng(0)
    runs = pd.DataFrame(_runs("reads", 2.0, -1.0, rng) + _runs("ignores", 0.0, 0.0, rng)
                        + _runs("backwards", -2.0, 1.0, rng))
    out = preference_contrasts(runs, SCALES, 500, 0)
    assert out["reads"]["follows"] and out["reads"]["pairs"] == 30
    assert out["reads"]["time_to_goal_s"]["mean"] == pytest.approx(-2.0, abs=0.01)
    assert out["reads"]["time_to_goal_s"]["ci90"][1] < 0 and out["reads"]["shock_physical"]["ci90"][1] < 0
    assert not out["ignores"]["follows"] and not out["backwards"]["follows"]
    assert out["backwards"]["shock_physical"]["ci90"][0] > 0


def test_a_pair_that_missed_the_goal_has_no_time_difference() -> None:
    rows = _runs("a", 2.0, -1.0, np.random.default_rng(1))
    rows[0] |= {"time_to_goal_s": float("nan"), "success": False}  # block, repeat 0, hurry: did not arrive
    out = preference_contrasts(pd.DataFrame(rows), SCALES, 200, 0)["a"]
    assert out["time_to_goal_s"]["n"] == 29 and out["shock_physical"]["n"] == 30
    assert out["reached_goal"] == {"hurry": 29, "fragile": 30}


def test_the_report_section_names_who_follows(tmp_path) -> None:
    import json

    from pipeline.report.sections import preferences

    runs = pd.DataFrame(_runs("reads", 2.0, -1.0, np.random.default_rng(2)) + _runs("ignores", 0.0, 0.0,
                                                                                     np.random.default_rng(3)))
    doc = {"contrast": ["hurry", "fragile"], "preferences": dict(CFG.controller.guidance.preferences),
           "interval": "90 %", "answerers": preference_contrasts(runs, SCALES, 200, 0), "episodes": []}
    (tmp_path / "preferences.json").write_text(json.dumps(doc))
    table = next(body for kind, body in preferences(tmp_path / "preferences.json").blocks if kind == "table")
    assert [(row[0], row[-1]) for row in table[1]] == [("reads", True), ("ignores", False)]
    assert preferences(tmp_path / "none.json").blocks == [("text", "Not run yet: `make preferences`.")]


def test_the_experiment_runs_both_preferences_and_the_stage_reads_and_commits_them(tmp_path, trained_weights,
                                                                                   mlflow_db) -> None:
    """+experiment=preferences at one pair (the rule table in the choices task, block, repeat 0), then
    stage=preferences: the contrast of that pair and the answers it used, exported as records; each episode
    a ledger row that re-runs it (the choices task and the preference among its overrides). v_max is the paper's:
    the small test model stalls at the block's face under the tuned 0.35 (test_adaptive.py)."""
    import json

    from pipeline.stages.preferences import preference_jobs
    from pipeline.tracking.ledger import episode_row, rerun_overrides
    from tests.conftest import run_cli

    common = (f"llm.cache.dir={tmp_path / 'cache'}", f"llm.cache.records={tmp_path / 'records'}",
              f"preferences.root={tmp_path / 'sweep'}")
    proc = run_cli("+experiment=preferences", "llm=rules", "terrain=block", "repeat=0", "llm.cache.mode=record",
                   f"model.weights={trained_weights}", "controller.params.v_max=0.5", *common, mlflow_uri=mlflow_db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted((tmp_path / "sweep" / "nmpc_adaptive").glob("[0-9]"))
    instructions = [json.loads((job / "adaptation.jsonl").read_text().splitlines()[0])["instruction"] for job in jobs]
    assert [i.endswith(CFG.controller.guidance.preferences[p]) for i, p in zip(instructions, ("hurry", "fragile"),
                                                                                strict=True)] == [True, True]
    proc = run_cli("stage=preferences", f"preferences.root={tmp_path / 'sweep'}", *common, mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "table")
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((tmp_path / "table" / "preferences.json").read_text())
    assert list(doc["answerers"]) == ["rules"] and doc["answerers"]["rules"]["pairs"] == 1
    assert {(e["preference"], e["terrain"]) for e in doc["episodes"]} == {("hurry", "block"), ("fragile", "block")}
    keys = {json.loads(line)["key"] for job in jobs for line in (job / "adaptation.jsonl").read_text().splitlines()}
    assert {p.stem for p in (tmp_path / "records").glob("*.json")} == keys
    rows = [episode_row(job, "preferences") for job in preference_jobs(tmp_path / "sweep")]
    assert [json.loads(r["overrides"])["controller.guidance.preference"] for r in rows] == ["hurry", "fragile"]
    assert all("llm.task=choices" in rerun_overrides(r) and "stage=control" in rerun_overrides(r) for r in rows)
    assert preference_jobs(tmp_path / "none") == []
