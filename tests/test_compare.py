"""Eq. 20 penalties on hand-computed cases, ties and a single method; a tiny comparison multirun;
the PPO baseline trains, stores and drives."""

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import InputError
from pipeline.metrics.breakdown import PHASES, phase_masks, reference_gap
from pipeline.metrics.comparison import write_tuning
from pipeline.metrics.penalties import INDICATORS, aggregate, improvements, penalties
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain
from pipeline.stages.compare import tuning_runs
from pipeline.tracking.mlflow import parent_run_id_for
from pipeline.tracking.rerun import entity_paths
from tests.conftest import SHORT_EPISODE, error_lines, layout_gaps, mlflow_runs, run_cli
from tests.test_sim import D_M, config

SCALES = dict.fromkeys(INDICATORS, 2.0)


def runs(rows: list[tuple[str, str, list[float]]]) -> pd.DataFrame:
    return pd.DataFrame([{"terrain": t, "method": m, "repeat": i, "success": True, **dict(zip(INDICATORS, v,
                                                                                              strict=True))}
                         for i, (t, m, v) in enumerate(rows)])


def test_penalties_by_hand() -> None:
    # roll, pitch, roll rate, pitch rate, ax, az
    table = penalties(runs([("stairs", "a", [0.1, 0.4, 1.0, 2.0, 10.0, 20.0]),
                            ("stairs", "a", [0.3, 0.4, 1.0, 2.0, 10.0, 20.0]),   # a's mean roll: 0.2
                            ("stairs", "b", [0.0, 0.8, 3.0, 2.0, 30.0, 20.0]),
                            ("stairs", "c", [0.4, 0.6, 2.0, 2.0, 20.0, 20.0])]), SCALES).set_index("method")
    assert table.loc["a", "repeats"] == 2 and table.loc["a", "max_abs_roll"] == pytest.approx(0.2)
    # min–max within the terrain: roll a 0.5, b 0, c 1; pitch a 0, b 1, c 0.5
    assert table.loc["a", "stability_paper"] == pytest.approx(0.25)
    assert table.loc["b", "stability_paper"] == pytest.approx(0.5) and table.loc["c", "stability_paper"] == 0.75
    assert table.loc["b", "swing_paper"] == pytest.approx(0.5)  # roll rate b 1, pitch rate tie → 0
    assert table.loc["a", "shock_paper"] == 0 and table.loc["c", "shock_paper"] == pytest.approx(0.25)
    assert table.loc["c", "aggregate_paper"] == pytest.approx((0.75 + 0.25 + 0.25) / 3)
    assert table.loc["b", "stability_physical"] == pytest.approx((0.0 + 0.8 / 2) / 2)
    assert table.loc["a", "shock_physical"] == pytest.approx((10 / 2 + 20 / 2) / 2)


def test_ties_and_a_single_method_normalise_to_zero() -> None:
    same = [0.2, 0.5, 1.0, 1.0, 5.0, 9.0]
    tie = penalties(runs([("block", "a", same), ("block", "b", same)]), SCALES)
    assert np.all(tie[[c for c in tie if c.endswith("_paper")]].to_numpy() == 0)
    single = penalties(runs([("block", "a", same)]), SCALES)
    assert single.aggregate_paper.iloc[0] == 0 and single.aggregate_physical.iloc[0] > 0
    assert np.isfinite(tie.to_numpy()[:, 2:].astype(float)).all()


def test_aggregate_and_improvement() -> None:
    table = penalties(runs([("t1", "a", [0.0] * 6), ("t1", "b", [1.0] * 6), ("t2", "a", [1.0] * 6),
                            ("t2", "b", [0.0] * 6), ("t3", "a", [0.0] * 6), ("t3", "b", [1.0] * 6)]), SCALES)
    means = aggregate(table, "paper")
    assert means == pytest.approx({"a": 1 / 3, "b": 2 / 3})
    assert improvements(means)["a"]["b"] == pytest.approx(50.0)
    assert improvements({"a": 0.0, "b": 0.0})["a"]["b"] != improvements({"a": 0.0, "b": 0.0})["a"]["b"]  # NaN


def test_the_paper_normalisation_ranges_over_the_paper_methods_only() -> None:
    rows = runs([("t", "a", [0.1] * 6), ("t", "b", [0.3] * 6), ("t", "geometric", [0.0] * 6)])
    table = penalties(rows, SCALES, ["a", "b"]).set_index("method")
    assert table.loc["a", "aggregate_paper"] == 0 and table.loc["b", "aggregate_paper"] == 1  # geometric's 0 ignored
    assert np.isnan(table.loc["geometric", "aggregate_paper"]) and table.loc["geometric", "aggregate_physical"] == 0
    assert set(aggregate(table.reset_index(), "paper")) == {"a", "b"}


def _paired(effect: float, repeats: int, seed: int = 0) -> pd.DataFrame:
    """Two methods on two terrains, b's indicators ``effect`` × a's plus shared per-seed noise."""
    rng, rows = np.random.default_rng(seed), []
    for terrain in ("t1", "t2"):
        for r in range(repeats):
            base = rng.uniform(0.5, 1.5, 6)
            for method, scale in (("a", 1.0), ("b", effect)):
                rows.append({"terrain": terrain, "method": method, "repeat": r, "success": 1.0,
                             **dict(zip(INDICATORS, base * scale, strict=True))})
    return pd.DataFrame(rows)


def test_paired_intervals_resolve_a_shared_noise_effect_and_cover_zero_without_one() -> None:
    from pipeline.metrics.comparison import statistics

    _, block = statistics(_paired(1.25, 10), SCALES, 500, 0, ours="a", reference="b")
    imp = block["improvement_physical_pct"]["a_vs_b"]
    assert block["repeats_per_cell"] == 10 and imp["n_pairs"] == 20
    assert imp["mean"] == pytest.approx(20.0) and imp["ci90"][0] == pytest.approx(20.0)  # paired: noise cancels
    noisy = _paired(1.0, 10).assign(max_abs_az=lambda d: d.max_abs_az * np.random.default_rng(1).uniform(0.8, 1.2,
                                                                                                         len(d)))
    lo, hi = statistics(noisy, SCALES, 500, 0, "a", "b")[1]["improvement_physical_pct"]["a_vs_b"]["ci90"]
    assert lo < 0 < hi and hi - lo < 10


@pytest.mark.long(seconds=50)
def test_the_interval_is_the_5th_to_95th_percentile_elementwise() -> None:
    """One interval for every caller: a vector of resamples, or resamples × cells (the ablation's)."""
    from pipeline.metrics.statistics import bounds, interval, resample_indices

    assert interval(np.arange(101.0)) == [5.0, 95.0]
    lo, hi = bounds(np.stack([np.arange(101.0), 2 * np.arange(101.0)], -1))
    assert lo.tolist() == [5.0, 10.0] and hi.tolist() == [95.0, 190.0]
    idx = resample_indices(np.array(["a", "a", "b", "b", "b"]), 50, 0)
    assert set(idx[:, :2].ravel()) <= {0, 1} and set(idx[:, 2:].ravel()) <= {2, 3, 4}


def test_a_tiny_comparison_multirun_writes_the_table_and_json(tmp_path, mlflow_db, trained_weights) -> None:
    proc = run_cli("+experiment=compare", "terrain=block", "controller=geometric,nmpc_fixed,nmpc_adaptive",
                   "repeat=0,1", f"model.weights={trained_weights}", SHORT_EPISODE, f"hydra.sweep.dir={tmp_path}",
                   f"llm.cache.dir={tmp_path / 'cache'}", "llm.cache.mode=record", mlflow_uri=mlflow_db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "comparison"
    summary = json.loads((out / "comparison.json").read_text())
    assert set(summary["aggregate"]) == {"nmpc_fixed", "nmpc_adaptive"}  # geometric: physical only
    assert set(summary["aggregate_physical"]) == {"geometric", "nmpc_fixed", "nmpc_adaptive"}
    assert summary["terrains"]["block"]["geometric"]["repeats"] == 2
    stats = summary["statistics"]
    assert stats["repeats_per_cell"] == 2
    imp = stats["improvement_physical_pct"]["nmpc_adaptive_vs_nmpc_fixed"]
    assert imp["n_pairs"] == 2 and imp["ci90"][0] <= imp["mean"] <= imp["ci90"][1]
    lo, hi = summary["terrains"]["block"]["nmpc_fixed"]["ci90"]["aggregate_physical"]
    assert lo <= summary["terrains"]["block"]["nmpc_fixed"]["aggregate_physical"] <= hi
    assert summary["events"]["block"] and all(e["instructions"] >= 1 for e in summary["events"]["block"].values())
    gap = summary["reference_gap"]["by_terrain"]["block"]  # geometric − nmpc_fixed, from the jobs' own logs
    assert gap["aggregate_physical"]["pairs"] == 2 and gap["approach_physical"]["pairs"] == 2
    assert all(0 < gap[f"tracking_{pair}_rms"][who] < 1 for pair in ("front", "rear")
               for who in ("reference", "method"))
    assert "| block | nmpc_fixed |" in (out / "comparison.md").read_text()
    assert all((out / f).stat().st_size > 0 for f in ("penalties_paper.png", "penalties_physical.png",
                                                       "raw_indicators.png", "comparison.csv"))
    from mlflow.tracking import MlflowClient

    parent = parent_run_id_for(tmp_path)
    assert "comparison.json" in {f.path for f in MlflowClient(mlflow_db).list_artifacts(parent)}
    assert len([r for r in mlflow_runs(mlflow_db) if r.data.tags.get("mlflow.parentRunId") == parent]) == 6
    # the same table again from the finished sweep with stage=compare
    proc = run_cli("stage=compare", f"compare.sweep_dir={tmp_path}", mlflow_uri=mlflow_db, out_dir=tmp_path / "c")
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert metrics["aggregate_physical.geometric"] == pytest.approx(summary["aggregate_physical"]["geometric"])
    assert metrics["aggregate.nmpc_fixed"] == pytest.approx(summary["aggregate"]["nmpc_fixed"])


def test_the_reference_gap_splits_a_course_into_phases_and_pairs_the_repeats() -> None:
    """Phases from the course's own edges and the robot's half length; a gap placed in one phase shows
    there, and only there, with the sign of geometric − NMPC."""
    spec = TerrainSpec.from_config(config("terrain=stairs_up").terrain)
    first, last = build_terrain(spec, D_M).feature_span
    assert (first, last) == pytest.approx((spec.feature_x, spec.feature_x + 4 * spec.tread))
    x = np.linspace(-1.0, 4.0, 501)
    masks = phase_masks(x, (first, last), 0.66)
    assert np.array_equal(masks["approach"] | masks["feature"] | masks["level_off"], np.ones_like(x, bool))
    assert x[masks["approach"]].max() < first - 0.66 < x[masks["feature"]].min() and x[masks["level_off"]].min() > last
    scales = dict.fromkeys(INDICATORS, 1.0)
    rows = []
    for repeat in range(6):
        for method, extra in (("geometric", 0.0), ("nmpc_fixed", 0.2 + 0.01 * repeat)):
            base = {name: 0.5 for name in INDICATORS}
            phases = {f"{p}.{name}": 0.3 + (extra if p == "level_off" and name == "max_abs_az" else 0.0)
                      for p in PHASES for name in INDICATORS}
            rows.append({"terrain": "stairs_up", "method": method, "repeat": repeat, **base, **phases,
                         "tracking_front_rms": 0.1 + extra, "tracking_rear_rms": 0.1})
    by = reference_gap(pd.DataFrame(rows), scales, 500, 0)["by_terrain"]["stairs_up"]
    level_off = by["level_off_physical"]
    assert level_off["pairs"] == 6 and level_off["mean"] == pytest.approx(-(0.2 + 0.025) / 6)
    assert level_off["ci90"][1] < 0 and by["approach_physical"]["mean"] == by["feature_physical"]["mean"] == 0
    assert by["tracking_front_rms"]["mean"] == pytest.approx(-0.225) and by["tracking_rear_rms"]["mean"] == 0


def test_tuning_ranks_each_configuration_by_its_paired_gap_and_marks_fewer_successes(tmp_path) -> None:
    """Three configurations on the reference's seeds: level with it, worse by a constant, and better but
    finishing fewer episodes — ranked by geometric − configuration, the last one marked."""
    scales = dict.fromkeys(INDICATORS, 1.0)
    rows = []
    for terrain in ("block", "stairs_up"):
        for repeat in range(5):
            for method, configuration, offset, success in (
                    ("geometric", "", 0.0, True), ("nmpc_fixed", "model.flippers=learned", 0.0, True),
                    ("nmpc_fixed", "model.flippers=kinematic", 0.1, True),
                    ("nmpc_fixed", "model.flippers=residual", -0.1, repeat < 3)):
                rows.append({"terrain": terrain, "repeat": repeat, "method": method, "configuration": configuration,
                             "success": float(success), "time_to_goal_s": 9.0 + offset if success else np.nan,
                             **{name: 0.5 + 0.01 * repeat + offset for name in INDICATORS}})
    ranking, paths = write_tuning(pd.DataFrame(rows), scales, 300, 0, tmp_path / "tuning")
    assert [r["configuration"] for r in ranking] == ["model.flippers=residual", "model.flippers=learned",
                                                     "model.flippers=kinematic"]
    level, worse = ranking[1], ranking[2]
    assert level["aggregate"]["mean"] == 0 and level["aggregate"]["pairs"] == 10
    assert worse["aggregate"]["mean"] == pytest.approx(-0.1) and worse["aggregate"]["ci90"][1] < 0
    assert set(worse["by_terrain"]) == {"block", "stairs_up"}
    assert worse["time_to_goal_s"]["method"] == pytest.approx(9.1)
    assert ranking[0]["fewer_successes"] and ranking[0]["success_rate"] == {"method": 0.6, "reference": 1.0}
    assert not level["fewer_successes"]
    table = paths[1].read_text()
    assert "| model.flippers=residual | +0.100 [" in table and "0.60 (fewer successes)" in table
    assert json.loads(paths[0].read_text()) == json.loads(json.dumps(ranking))


def test_tuning_without_its_reference_sweep_names_the_command(tmp_path) -> None:
    with pytest.raises(InputError, match=r"reference sweep .*missing holds no finished job \(run python -m "
                                         r"pipeline \+experiment=tuning_reference first\)"):
        tuning_runs(tmp_path, tmp_path / "missing")


@pytest.mark.long(seconds=40)
def test_ppo_trains_stores_and_drives(tmp_path, mlflow_db) -> None:
    store = tmp_path / "ppo"
    common = [f"ppo.store={store}", "ppo.total_steps=600", "ppo.n_steps=128", "ppo.batch_size=64",
              "ppo.checkpoint_every=300", "~ppo.terrains.stairs_up", "~ppo.terrains.stairs_down",
              "sim.timeout_s=5"]  # episodes of 5 s: the structure is what is checked here
    evaluation = ["ppo.evaluation.episodes=2", "~ppo.held_out.stairs_up", "~ppo.held_out.stairs_down"]
    proc = run_cli("stage=train_ppo", *common, *evaluation, mlflow_uri=mlflow_db, out_dir=tmp_path / "train")
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((tmp_path / "train" / "metrics.json").read_text())
    # PPO, chance and the geometric controller on the same env seeds, on training and held-out geometry
    episodes = json.loads((tmp_path / "train" / "evaluation.json").read_text())["episodes"]
    assert len(episodes) == 3 * 2 * 2 and {e["terrain"] for e in episodes} == {"block"}
    for geometry in ("training", "held_out"):
        seeds = {p: [e["seed"] for e in episodes if e["policy"] == p and e["geometry"] == geometry]
                 for p in ("ppo", "random", "geometric")}
        assert seeds["ppo"] == seeds["random"] == seeds["geometric"] and len(set(seeds["ppo"])) == 2
    assert metrics["eval.held_out.geometric.episodes"] == 2 and "eval.training.random.return_mean" in metrics
    assert metrics["timesteps"] >= 600 and (store / metrics["store"].split("/")[-1] / "ppo.zip").exists()
    assert list((store / metrics["store"].split("/")[-1] / "checkpoints").glob("ppo_*_steps.zip"))
    proc = run_cli("stage=control", "controller=ppo", "terrain=block", *common,
                   mlflow_uri=mlflow_db, out_dir=tmp_path / "drive")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "drive" / "metrics.json").read_text())["controller"] == "ppo"
    assert layout_gaps(tmp_path / "drive" / "episode.rrd") == (set(), set())  # its action and value, no NMPC panel
    assert {"/ppo/action/a0", "/ppo/value"} <= entity_paths(tmp_path / "drive" / "episode.rrd")
    proc = run_cli("stage=control", "controller=ppo", f"ppo.store={tmp_path / 'none'}", "sim.timeout_s=1",
                   "stores.build_missing=false", mlflow_uri=mlflow_db, out_dir=tmp_path / "missing")
    [line] = error_lines(proc)
    assert proc.returncode == 2
    assert line.startswith(f"error: stage=control controller=ppo needs the PPO policy (not in {tmp_path / 'none'}/")
    assert line.endswith("run `lgnmpc stage=train_ppo` with this config first, or drop stores.build_missing=false "
                         "to build on demand")


def test_the_sensitivity_table_pairs_each_probe_with_lambda_0_on_the_same_repeats(tmp_path) -> None:
    from pipeline.metrics.comparison import write_sensitivity

    rows = _paired(0.8, 10).query("terrain == 't1'").assign(
        method="nmpc_oracle_ascend", probe=lambda d: np.where(d.index % 2 == 0, "[]", "[v_ref]"),
        oracle_class="ascend", time_to_goal_s=12.0)
    summary, paths = write_sensitivity(rows, SCALES, 300, 0, tmp_path)
    probe = summary["probes"]["[v_ref]"]
    assert summary["repeats"] == list(range(10)) and probe["episodes"] == 10
    assert probe["improvement_physical_pct"]["mean"] == pytest.approx(20.0)  # 0.8 × λ_0's indicators
    assert summary["probes"]["[]"]["improvement_physical_pct"]["ci90"] == [0.0, 0.0]
    assert "| [v_ref] | 1.00 |" in paths[1].read_text()
    with pytest.raises(Exception, match="no λ_0 jobs"):
        write_sensitivity(rows[rows.probe != "[]"], SCALES, 300, 0, tmp_path)
