"""The whole chain at CI scale (`make run EXP=smoke`): stage=all → the comparison multirun → a λ
search → the report; plus the λ sweeps and the generalisation course's segmentation."""

import itertools
import json
import re

import numpy as np
import pytest
import yaml

from pipeline.results import read_ledger
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain
from pipeline.stages.generalize import segments
from tests.conftest import REPO, SHORT_EPISODE, mlflow_runs, run_cli
from tests.test_sim import config


@pytest.mark.slow
def test_the_smoke_chain_end_to_end(tmp_path) -> None:
    """~5 min with both cores busy, so outside the CI set (`make test-slow`; `make golden` runs the same chain
    and CI replays its ledger, tests/golden/)."""
    db = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = run_cli("stage=all", "+experiment=smoke", "llm.cache.mode=record", f"llm.cache.dir={tmp_path / 'cache'}",
                   mlflow_uri=db, out_dir=tmp_path / "all")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # not a terminal: sparse progress lines, no bar updates, no third-party banners
    log = proc.stdout + proc.stderr
    assert "\r" not in log and "pybullet build time" not in log and len(log.splitlines()) < 100, log
    assert "all/s0 finished in" in proc.stdout
    proc = run_cli("+experiment=[compare,smoke]", "hydra/launcher=local_parallel", "repeat=0", "llm.cache.mode=record",
                   f"llm.cache.dir={tmp_path / 'cache'}", f"hydra.sweep.dir={tmp_path / 'cmp'}", mlflow_uri=db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # SmolLM2's answers replayed from the golden's records (recording them needs `make local-llm`)
    golden = [f"llm.cache.records={REPO / 'tests' / 'golden' / 'llm'}", "llm.cache.mode=replay",
              f"llm.cache.dir={tmp_path / 'cache'}"]
    proc = run_cli("+experiment=[regulators,smoke]", "repeat=0", *golden, f"hydra.sweep.dir={tmp_path / 'reg'}",
                   mlflow_uri=db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = run_cli("stage=generalize", "llm=smollm2", "+experiment=smoke", *golden, mlflow_uri=db,
                   out_dir=tmp_path / "gen-smollm2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = run_cli("+experiment=[sweep_optuna,smoke]", "terrain=stairs_down", "hydra.sweeper.n_trials=2",
                   f"hydra.sweep.dir={tmp_path / 'sweep'}", mlflow_uri=db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    prefs = f"preferences.root={tmp_path / 'prefs'}"  # the chain's one preference episode, the fine-tuned model's
    proc = run_cli("+experiment=[preferences,smoke]", "llm=smollm2_ft", "controller.guidance.preference=hurry",
                   "terrain=stairs_down", "repeat=0", *golden, prefs, mlflow_uri=db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = run_cli("stage=report", "+experiment=smoke", f"report.dir={tmp_path / 'report'}", prefs,
                   f"llm.cache.dir={tmp_path / 'cache'}", mlflow_uri=db, out_dir=tmp_path / "rep")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the ledger: every episode behind the report, and exactly the LLM records they used beside it
    ledger = read_ledger(tmp_path / "report" / "runs.csv")
    assert [r["section"] for r in ledger] == ["comparison"] * 21 + ["generalization", "sweep"] + ["regulators"] * 3 \
        + ["generalization", "preferences"]
    assert {r["llm"] for r in ledger[-5:-1]} == {"smollm2"} and ledger[-2]["llm_model"] == "SmolLM2-135M-Instruct-Q4_1"
    assert ledger[-1]["llm"] == "smollm2_ft" and json.loads(ledger[-1]["overrides"]) == {
        "+experiment": "smoke", "controller.guidance.preference": "hurry", "llm.task": "choices"}
    used = {k for r in ledger for k in r["llm_keys"].split()}
    assert used and {p.stem for p in (tmp_path / "report" / "llm").glob("*.json")} == used
    assert all(r["llm_keys"] for r in ledger if r["controller"] == "nmpc_adaptive")
    assert not any(r["llm_keys"] for r in ledger if r["controller"] == "nmpc_freeze_only")  # freezes, no questions
    assert all(json.loads(r["overrides"]) == {"+experiment": "smoke"} for r in ledger if r["section"] != "sweep"
               and r["llm"] == "rules")

    summary = json.loads((tmp_path / "report" / "comparison.json").read_text())
    assert set(summary["aggregate"]) == {"nmpc_adaptive", "nmpc_fixed", "ppo"}  # the paper's three
    assert set(summary["aggregate_physical"]) == {"nmpc_adaptive", "nmpc_fixed", "ppo", "geometric", "nmpc_freeze_only",
                                                  "nmpc_oracle_ascend", "nmpc_oracle_descend"}
    assert summary["statistics"]["repeats_per_cell"] == 1
    assert {"nmpc_adaptive_vs_nmpc_fixed", "nmpc_adaptive_vs_ppo", "nmpc_freeze_only_vs_nmpc_fixed"} <= \
        set(summary["statistics"]["improvement_physical_pct"])
    assert set(summary["terrains"]) == {"block", "stairs_up", "stairs_down"}
    for rows in summary["terrains"].values():
        for r in rows.values():
            assert {"stability_paper", "swing_physical", "shock_paper", "max_abs_az", "success_rate"} <= set(r)
    # provenance names ledger rows, not ids in a database the reader does not have
    entries = [(t, m, e) for t, methods in summary["provenance"]["runs"].items() for m, es in methods.items()
               for e in es]
    assert sorted(e["ledger_row"] for *_, e in entries) == list(range(1, 22))
    for terrain, method, e in entries:
        row = ledger[e["ledger_row"] - 1]
        assert (row["terrain"], row["controller"], int(row["repeat"])) == (terrain, method, e["repeat"])
    names = {r.info.run_name.split(" #")[0] for r in mlflow_runs(db)}  # a multirun job's: "… #<job>"
    assert {"datagen/s0", "train/s0", "ablation/s0", "train_ppo/s0", "generalize/s0", "imu/s0", "all/s0"} <= names
    assert {f"control/{m}/{t}/s0-r0" for m in ("nmpc_adaptive", "nmpc_fixed", "ppo", "geometric")
            for t in ("block", "stairs_up", "stairs_down")} <= names
    page = (tmp_path / "report" / "report.md").read_text()
    for title in ("Comparison across terrains", "Generalisation", "loss ablation", "PPO baseline", "IMU",
                  "Regulators side by side", "SmolLM2-135M-Instruct-Q4_1"):
        assert title in page
    assert "| stairs_down | optuna | 2 |" in page and "Not run yet" not in page
    # each paper claim with a verdict in words; the regulator named; no ids of a database the reader lacks
    assert page.count("Paper claim") == 4 and page.count("a deterministic rule table") >= 3
    assert "the freezes' cost" in page and "Event-aligned view" in page
    assert "MLflow run" not in page
    figures = sorted(p.name for p in (tmp_path / "report" / "figures").iterdir())
    assert len(figures) >= 8 and all(f"](figures/{f})" in page for f in figures)
    html = (tmp_path / "report" / "report.html").read_text()
    assert html.count("<img ") == len(figures) and "<table>" in html
    assert "<strong>" in html and "**" not in re.sub(r"<code>.*?</code>", "", html)
    assert json.loads((tmp_path / "report" / "ablation.json").read_text())["variants"] == ["1", "2", "3", "3-over"]
    assert "| held-out | random |" in page and "| outside |" in page
    generalize = json.loads((tmp_path / "all" / "generalize" / "per_height.json").read_text())
    assert [round(r["height_m"], 2) for r in generalize] == [0.10, 0.15, 0.20, 0.25]


def test_the_committed_report_names_no_machine_paths_or_run_ids() -> None:
    """Outputs inside the checkout are named relative to it; provenance is ledger rows, not MLflow ids."""
    page = (REPO / "reports" / "report.md").read_text()
    assert not re.search(r"`/(tmp|home|root|work|Users)/", page) and "MLflow run" not in page
    provenance = json.loads((REPO / "reports" / "comparison.json").read_text())["provenance"]
    assert "run_id" not in json.dumps(provenance) and provenance["ledger"] == "runs.csv"


def test_the_committed_protocols_are_honest() -> None:
    """The ablation is scored on ≥ 100 test windows of episodes of their own, with intervals, from ≥ 3
    seeds; the generalisation course has a height outside the training range; PPO is read against chance."""
    a = json.loads((REPO / "reports" / "ablation.json").read_text())
    assert a["test_windows"] >= 100 and len(a["seeds"]) >= 3 and a["horizon"] == 10
    assert a["splits"]["test"]["dataset_hash"] != a["splits"]["train_validation_dataset_hash"]
    assert all(len(r["ci90"]) == 10 for per_comp in a["rmse"].values() for r in per_comp.values())
    page = (REPO / "reports" / "report.md").read_text()
    assert "| outside |" in page and "Loss weights chosen on the validation episodes" in page
    assert "| held-out | random |" in page and "| FTR-Bench |" in page


def test_the_committed_comparison_can_resolve_the_effect() -> None:
    """≥ 10 paired repeats per cell, the adaptive-vs-fixed interval at most 10 points wide, the paper
    normalisation over the paper's three methods, the attribution rows and a verdict on each claim."""
    c = json.loads((REPO / "reports" / "comparison.json").read_text())
    stats = c["statistics"]
    assert stats["repeats_per_cell"] >= 10 and set(c["aggregate"]) == {"nmpc_adaptive", "nmpc_fixed", "ppo"}
    for versus in ("nmpc_fixed", "ppo"):
        imp = stats["improvement_physical_pct"][f"nmpc_adaptive_vs_{versus}"]
        assert imp["n_pairs"] >= 30 and imp["ci90"][0] <= imp["mean"] <= imp["ci90"][1]
    lo, hi = stats["improvement_physical_pct"]["nmpc_adaptive_vs_nmpc_fixed"]["ci90"]
    assert hi - lo <= 10
    assert {"nmpc_freeze_only", "nmpc_oracle_ascend", "nmpc_oracle_descend"} <= set(c["aggregate_physical"])
    page = (REPO / "reports" / "report.md").read_text()
    assert re.search(r"The paper's \+42 % is \*\*(inside|below|above) the interval\*\*", page)
    assert "Event-aligned view" in page and "**descend** on stairs_down" in page


def test_the_committed_report_compares_the_regulators_with_real_smollm2_answers() -> None:
    """≥ 20 SmolLM2 records with real token usage from the pinned model file, named by the ledger's regulators
    rows (every terrain × 10 repeats) and its course row; the report's section names the model."""
    sha = yaml.safe_load((REPO / "conf" / "llm" / "smollm2.yaml").read_text())["server"]["sha256"]
    records = [json.loads(p.read_text()) for p in (REPO / "cache" / "llm").glob("*.json")]
    smol = [r for r in records if r["request"]["model"] == "SmolLM2-135M-Instruct-Q4_1"]
    assert len(smol) >= 20
    assert all(r["response"]["usage"]["prompt_tokens"] > 0 and r["response"]["usage"]["completion_tokens"] > 0
               and r["meta"]["runtime"]["model_sha256"] == sha and r["meta"]["latency_s"] > 0.05 for r in smol)
    assert all(r["request"]["sampling"]["response_format"]["schema"]["additionalProperties"] is False for r in smol)
    ledger = read_ledger(REPO / "reports" / "runs.csv")
    rows = [r for r in ledger if r["llm"] == "smollm2"]
    assert sorted({(r["terrain"], r["repeat"]) for r in rows if r["section"] == "regulators"}) == sorted(
        itertools.product(["block", "stairs_down", "stairs_up"], [str(i) for i in range(10)]))
    assert any(r["section"] == "generalization" for r in rows)
    assert {k for r in rows for k in r["llm_keys"].split()} == {r["key"] for r in smol}
    page = (REPO / "reports" / "report.md").read_text()
    section = page[page.index("## Regulators side by side"):]
    assert "SmolLM2-135M-Instruct-Q4_1" in section and "Gate outcome:" in section and "× faster" in section


def test_the_committed_report_sets_the_fine_tuned_model_beside_the_rules_and_names_who_follows() -> None:
    """The fine-tuned SmolLM2's regulator episodes (every terrain × 10 repeats, and its course) and the
    preference experiment's episodes are ledger rows; the report says how far the best language-model setting
    falls short of the labelled set's bar and which answerers follow the operator's words."""
    ledger = read_ledger(REPO / "reports" / "runs.csv")
    ft = [r for r in ledger if r["llm"] == "smollm2_ft" and r["section"] == "regulators"]
    assert sorted((r["terrain"], r["repeat"]) for r in ft) == sorted(
        itertools.product(["block", "stairs_down", "stairs_up"], [str(i) for i in range(10)]))
    assert any(r["llm"] == "smollm2_ft" and r["section"] == "generalization" for r in ledger)
    doc = json.loads((REPO / "reports" / "preferences.json").read_text())
    rows = [r for r in ledger if r["section"] == "preferences"]
    assert len(rows) == len(doc["episodes"]) == 180
    assert {json.loads(r["overrides"])["controller.guidance.preference"] for r in rows} == set(doc["contrast"])
    page = (REPO / "reports" / "report.md").read_text()
    best = json.loads((REPO / "reports" / "llm_eval.json").read_text())["best"]
    labelled = page[page.index("## The language model on a labelled set"):]
    assert f"**{best['answerer']}**" in labelled and ("It falls short" in labelled) == (not best["meets"])
    # the comparison's regulator is named once: the preference experiment's rule table (choices) is not it
    assert "not a language model; `llm=rules`" not in page
    closed_loop = page[page.index("## An operator preference in the closed loop"):]
    assert all(f"| {name} |" in closed_loop for name in doc["answerers"])


def test_course_segments_split_at_the_gaps() -> None:
    cfg = config()
    terrain = build_terrain(TerrainSpec.from_config(cfg.generalize.course), 0.0625)
    segs = segments(terrain)
    assert [round(h, 2) for h, *_ in segs] == [0.10, 0.15, 0.20, 0.25]
    assert segs[0][2] == -np.inf and segs[-1][3] == np.inf
    for (_, end, _, hi), (_, _, lo, _) in itertools.pairwise(segs):
        assert hi == lo and end < hi


def test_optuna_sweep_finds_the_best_trial_and_the_report_shows_it(tmp_path, trained_weights) -> None:
    # a database of its own: the report reads every run of its experiment, and other tests' episodes used
    # LLM caches this one does not have
    mlflow_db = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = run_cli("+experiment=sweep_optuna", "terrain=block", "hydra.sweeper.n_trials=2", SHORT_EPISODE,
                   f"model.weights={trained_weights}", f"hydra.sweep.dir={tmp_path}", mlflow_uri=mlflow_db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    best = yaml.safe_load((tmp_path / "optimization_results.yaml").read_text())
    jobs = [json.loads((tmp_path / str(i) / "metrics.json").read_text()) for i in range(2)]
    assert best["best_value"] == pytest.approx(min(j["sweep_objective"] for j in jobs))
    assert set(best["best_params"]) >= {"controller.params.v_ref", "controller.params.W_pitch"}
    committed = sorted(p.name for p in (REPO / "cache" / "llm").glob("*.json"))
    proc = run_cli("stage=report", f"report.dir={tmp_path / 'report'}", f"llm.cache.dir={tmp_path / 'llm_cache'}",
                   mlflow_uri=mlflow_db, out_dir=tmp_path / "r")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # a report written elsewhere keeps its records beside it: the committed cache is untouched
    assert sorted(p.name for p in (REPO / "cache" / "llm").glob("*.json")) == committed
    assert (tmp_path / "cache" / "llm").is_dir()
    page = (tmp_path / "report" / "report.md").read_text()
    assert f"| block | optuna | 2 | {best['best_value']:.3g} |" in page


def test_grid_sweep_runs_every_point(tmp_path, trained_weights, mlflow_db) -> None:
    proc = run_cli("+experiment=sweep_grid", "terrain=block", "controller.params.v_ref=0.2,0.3",
                   "controller.params.W_pitch=15.0", "controller.params.du_max=0.18", SHORT_EPISODE,
                   f"model.weights={trained_weights}", f"hydra.sweep.dir={tmp_path}", mlflow_uri=mlflow_db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = (tmp_path / "summary.csv").read_text().splitlines()
    assert len(rows) == 3 and "sweep_objective" in rows[0]
