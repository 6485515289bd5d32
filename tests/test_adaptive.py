"""The language-guided adaptive NMPC end to end (Algorithm 1): guidance triggers, closed loop through
the real CLI, replay determinism offline, and no secret anywhere after a run with a key."""

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.adapt.adaptive import AdaptiveNmpc
from pipeline.adapt.regulator import LanguageRegulator
from pipeline.adapt.specs import AdaptationSpec, LlmSpec, PromptSpec
from pipeline.control.model import analytic_model
from pipeline.control.nmpc import NeuralMpc
from pipeline.control.specs import NmpcSpec
from pipeline.tracking.rerun import entity_paths
from tests.conftest import REPO, layout_gaps, mlflow_runs, offline_env, run_cli, same_recording
from tests.fake_llm import FakeLlm
from tests.test_sim import config

ADAPTIVE = ("stage=control", "controller=nmpc_adaptive")


def _adaptive(cfg) -> AdaptiveNmpc:
    mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
    spec = replace(AdaptationSpec.from_config(cfg), track_length=0.5, reach=0.6)
    return AdaptiveNmpc(mpc, LanguageRegulator(LlmSpec.from_config(cfg.llm), spec.editable, spec.choices, 0.1,
                                                 1.0), spec)


def _level(t: float, pitch: float = 0.0) -> SimpleNamespace:
    return SimpleNamespace(t=t, state=np.array([0.0, 0.0, pitch, 0.0, 0.0]))


def test_instructions_at_start_on_persistent_class_changes_and_on_schedule(tmp_path) -> None:
    cfg = config("controller=nmpc_adaptive", f"llm.cache.dir={tmp_path}",
                 "+controller.guidance.schedule=[{at_s: 0.35, text: 'stop at the red line'}]")
    ctrl = _adaptive(cfg)
    classes = ["flat", "flat", "flat", "descend", "descend", "flat", "descend", "descend", "descend", "descend"]
    issued = [ctrl._instruction(_level(0.1 * i), c) for i, c in enumerate(classes)]
    on = cfg.controller.guidance.on_class
    assert issued == [on.flat, None, None, None, "stop at the red line", None, None, None, on.descend, None]
    ctrl.regulator.close()


def test_no_instruction_mid_climb_the_change_waits_until_the_robot_levels(tmp_path) -> None:
    cfg = config("controller=nmpc_adaptive", f"llm.cache.dir={tmp_path}")
    ctrl, limit = _adaptive(cfg), cfg.controller.guidance.max_pitch_rad
    pitch = [0.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0]  # climbing, then level on the landing
    classes = ["ascend", "flat", "flat", "flat", "flat", "flat", "flat", "flat", "flat"]
    issued = [ctrl._instruction(_level(0.1 * i, p), c) for i, (p, c) in enumerate(zip(pitch, classes, strict=True))]
    assert pitch[1] > limit and issued[:6] == [cfg.controller.guidance.on_class.ascend, *[None] * 5]
    assert issued[6:] == [None, None, cfg.controller.guidance.on_class.flat]  # persisted hold_cycles once level
    ctrl.regulator.close()


def test_the_footprint_decides_the_class_front_edge_first() -> None:
    from pipeline.adapt.prompt import terrain_summary

    cfg = config("controller=nmpc_adaptive")
    offsets = np.arange(-32, 33) * 0.0625
    summary = lambda h: terrain_summary(h, 0.0625, 0.55, 0.6, PromptSpec.from_config(cfg.adapt.prompt))  # noqa: E731
    assert summary(np.where(offsets > 0.9, 0.2, 0.0)).terrain_class == "flat"  # beyond the front tip
    rise = summary(np.where(offsets > 0.5, 0.2, 0.0))
    assert rise.terrain_class == "ascend" and rise.step_height_m == pytest.approx(0.2)
    # on a block: a rise under the rear half, a drop ahead of the front tip's reach → descend
    block = summary(np.where((offsets > -0.4) & (offsets < 0.45), 0.2, 0.0))
    assert block.terrain_class == "descend" and block.edge_distance_m > 0
    # the rear half still on the last step of a descent: not flat yet
    assert summary(np.where(offsets < -0.3, 0.17, 0.0)).terrain_class == "descend"


def _adaptive_run(out: Path, weights: Path, cache_dir: Path, mlflow_db: str, *extra: str, env=None):
    proc = run_cli(*ADAPTIVE, f"model.weights={weights}", f"llm.cache.dir={cache_dir}", *extra,
                   mlflow_uri=mlflow_db, out_dir=out, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    updates = [json.loads(line) for line in (out / "adaptation.jsonl").read_text().splitlines()]
    return metrics, updates


def test_closed_loop_records_then_replays_offline_identically(tmp_path, trained_weights, mlflow_db) -> None:
    """On the block (flat, ascend, descend, flat), the terrain the small test model was trained on. On
    stairs_down that model predicts a nose-dive off the last step dearer than stopping: a converged
    SQP stops there on 6 of 6 seeds, three iterations a cycle on 4, two on none (with the model that
    `make run` trains, every bench seed and comparison repeat descends). The small model also stalls at the
    block's face under the tuned λ_0's v_max (0.35; the trained one reaches the goal in every comparison run),
    so v_max is the paper's 0.5 here."""
    cache_dir, v_max = tmp_path / "cache", "controller.params.v_max=0.5"
    first, updates = _adaptive_run(tmp_path / "a", trained_weights, cache_dir, mlflow_db, "terrain=block", v_max,
                                   "llm.cache.mode=record")
    second, replayed = _adaptive_run(tmp_path / "b", trained_weights, cache_dir, mlflow_db, "terrain=block", v_max,
                                     "llm.cache.mode=replay", env=offline_env())
    assert first["success"] and first["adapt_instructions"] >= 2 and first["adapt_applied"] >= 2
    assert any(u["after"] != u["before"] for u in updates)  # guidance changed λ
    assert {k: v for k, v in first.items() if not k.startswith("wall_")} == \
        {k: v for k, v in second.items() if not k.startswith("wall_")}
    assert [(u["cycle"], u["after"]) for u in updates] == [(u["cycle"], u["after"]) for u in replayed]
    assert not any(u["cached"] for u in updates) and all(u["cached"] for u in replayed)
    assert {u["terrain"]["class"] for u in updates} >= {"flat", "descend"}
    # every λ change went to MLflow (step = cycle) and to the .rrd
    run = next(r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(tmp_path / "a"))
    from mlflow.tracking import MlflowClient

    history = MlflowClient(mlflow_db).get_metric_history(run.info.run_id, "lambda.v_ref")
    assert [m.step for m in history] == [u["cycle"] for u in updates if u["after"]["v_ref"] != u["before"]["v_ref"]]
    recorded = {"/lambda/speeds_m_per_s/v_ref", "/lambda/state_weights_W/W_pitch", "/adapt/1_prompt",
                "/adapt/2_answer", "/adapt/3_gate", "/world/nmpc/predicted", "/world/nmpc/reference",
                "/reference/pitch", "/height_map", "/world/height_map", "/wall/nmpc_solve_ms", "/nmpc/status",
                "/nmpc/cost", "/nmpc/cost_terms/pitch", "/nmpc/cost_terms/v"}
    assert recorded <= entity_paths(tmp_path / "a" / "episode.rrd")
    assert layout_gaps(tmp_path / "a" / "episode.rrd") == (set(), set())
    # the replay's recording equals the recording run's on the simulation timeline (solve times aside)
    assert same_recording(tmp_path / "a" / "episode.rrd", tmp_path / "b" / "episode.rrd")


def test_the_committed_cache_replays_the_first_instruction_offline(tmp_path, trained_weights, mlflow_db) -> None:
    """A fresh clone's committed entries: the t = 0 prompt (reset state) is replayed without network."""
    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()
    (cache_dir / "llm").symlink_to(REPO / "cache" / "llm")
    _, updates = _adaptive_run(tmp_path / "run", trained_weights, cache_dir, mlflow_db, "terrain=stairs_down",
                               "llm.cache.mode=replay", "sim.timeout_s=0.3", env=offline_env())
    assert len(updates) == 1 and updates[0]["cached"] and "flat-efficient" in updates[0]["response"]


def test_a_replay_miss_stops_the_run_with_the_key(tmp_path, trained_weights, mlflow_db) -> None:
    proc = run_cli(*ADAPTIVE, f"model.weights={trained_weights}", f"llm.cache.dir={tmp_path / 'empty'}",
                   "llm=qwen_plus", "sim.timeout_s=0.3", mlflow_uri=mlflow_db, out_dir=tmp_path / "run",
                   env=offline_env())
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and "no cached answer for key" in err[0] and "provider dashscope" in err[0]


def test_no_trace_of_the_api_key_after_a_recorded_run(tmp_path, trained_weights) -> None:
    secret = "sk-FAKE-never-store-me-7c1e2d3f4a5b"
    mlflow_db = f"sqlite:///{tmp_path / 'mlflow' / 'mlflow.db'}"
    edits = json.dumps({"v_ref": 0.2, "W_pitch": 22})
    with FakeLlm(default=("ok", f"Here you go:\n```json\n{edits}\n```")) as fake:
        _adaptive_run(tmp_path / "run", trained_weights, tmp_path / "cache", mlflow_db, "terrain=block",
                      "llm=qwen_plus", "llm.cache.mode=record", f"llm.base_url={fake.dashscope_url}",
                      "sim.timeout_s=3", env={"DASHSCOPE_API_KEY": secret})
    assert fake.requests and all(r["headers"]["authorization"] == f"Bearer {secret}" for r in fake.requests)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert any(p.suffix == ".rrd" for p in files) and any(p.name == "mlflow.db" for p in files)
    assert any(p.suffix == ".log" for p in files) and any(".diskcache" in p.parts for p in files)
    leaks = [str(p) for p in files if secret.encode() in p.read_bytes()]
    assert not leaks, f"the key leaked into {leaks}"
    assert not any(fake.dashscope_url.encode() in p.read_bytes() for p in (tmp_path / "cache").rglob("*")
                   if p.is_file()), "a base URL in the cache"


def test_guidance_needs_every_class(tmp_path) -> None:
    cfg = config("controller=nmpc_adaptive", f"llm.cache.dir={tmp_path}", "~controller.guidance.on_class.descend")
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match="descend"):
        _adaptive(cfg)


def test_the_freeze_holds_the_last_command_and_keeps_the_shifted_plan() -> None:
    cfg = config("controller=nmpc_fixed", "terrain=flat")
    mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
    from tests.test_nmpc import run_closed_loop

    run_closed_loop(cfg, mpc, steps=20)
    u, plan = mpc.u_prev.copy(), mpc.plan.copy()
    assert u[0] > 0.2  # moving
    held = mpc.hold()
    assert np.array_equal(held, u) and np.array_equal(mpc.u_prev, u)  # no jolt, no zero in B_t
    assert np.array_equal(mpc.plan[:-1], plan[1:]) and np.array_equal(mpc.plan[-1], plan[-1])


def test_the_choices_task_drives_the_closed_loop(tmp_path, trained_weights, mlflow_db) -> None:
    """llm.task=choices with the rule table: the climb's answer is a word per group, and code sets λ from it
    (level raised: W_pitch 20, through the rate cap and eq. 19's smoothing). v_max as in the test above."""
    metrics, updates = _adaptive_run(tmp_path / "c", trained_weights, tmp_path / "cache", mlflow_db, "terrain=block",
                                     "controller.params.v_max=0.5", "llm.task=choices", "llm.cache.mode=record")
    assert metrics["adapt_applied"] >= 2 and all(u["error"] is None and not u["dropped"] for u in updates)
    climb = next(u for u in updates if u["terrain"]["class"] == "ascend")
    assert '"level": "raise"' in climb["response"] and '"flippers": "raise"' in climb["response"]
    assert climb["edits"]["W_pitch"] == 20.0 and climb["before"]["W_pitch"] < climb["after"]["W_pitch"] < 20.0
