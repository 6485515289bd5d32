"""Algorithm 1's while loop for any controller: build the terrain, reset the episode, observe →
command → step until goal, tip-over or timeout, with the Rerun recording next to the loop; then the
raw indicators (Sec. V-D) and the controller's own numbers (solver, adaptation).
Used by ``stage=control`` (one episode) and ``stage=generalize`` (the multi-height course).
"""

import json
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from pipeline.adapt.regulator import LanguageRegulator
from pipeline.control.adaptive import AdaptiveNmpc
from pipeline.control.geometric import GeometricController
from pipeline.control.nmpc import NeuralMpc, learned_model, model_functions
from pipeline.errors import ConfigError
from pipeline.imu.readers import write_sim_log
from pipeline.kinematics.model import check_compatible, weights_path
from pipeline.metrics.indicators import raw_indicators
from pipeline.metrics.penalties import run_penalty
from pipeline.results import Scalar
from pipeline.sim import recording
from pipeline.sim.episode import Episode
from pipeline.sim.terrain import Terrain, build_terrain
from pipeline.tracking.mlflow import MlflowRun
from pipeline.tracking.rerun import recording as rerun_recording


def neural_mpc(cfg: DictConfig) -> NeuralMpc:
    """The NMPC with f_θ from ``model.weights`` or the model store entry of this config, linearised by
    the backend ``controller.solver.model`` (compiled | casadi | l4casadi)."""
    path = weights_path(cfg)
    f, _, meta = learned_model(path)
    n_m, k = int(cfg.sim.sensing.n_m), int(cfg.sim.sensing.history)
    check_compatible(meta, {"n_m": n_m, "k": k}, str(path))
    return NeuralMpc(cfg.controller, cfg.robot, cfg.sim, f, model_functions(cfg.controller, path, n_m, k))


def make_controller(cfg: DictConfig):
    name = cfg.controller.name
    if name == "geometric":
        return GeometricController.from_config(cfg.controller, cfg.robot, float(cfg.sim.sensing.d_m))
    if name == "nmpc_fixed":
        return neural_mpc(cfg)
    if name == "ppo":
        from pipeline.baselines.ppo import PpoController

        return PpoController(cfg.controller, cfg)
    if name == "nmpc_adaptive":
        return AdaptiveNmpc(neural_mpc(cfg), LanguageRegulator(cfg.llm, cfg.adapt), cfg.controller.guidance,
                            cfg.adapt, float(cfg.robot.track.wheel_base))
    raise ConfigError(f"controller={name!r} is not a controller; available: geometric, nmpc_fixed, "
                      "nmpc_adaptive, ppo")


def adaptation_metrics(controller: AdaptiveNmpc, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    """Every λ change to MLflow (step = control cycle) and ``adaptation.jsonl``; counts and final λ."""
    updates = controller.updates
    path = out_dir / "adaptation.jsonl"
    path.write_text("".join(json.dumps(u.as_dict(), ensure_ascii=False) + "\n" for u in updates))
    run.log_artifact(path)
    for u in updates:
        if u.changed:
            run.log_metrics({f"lambda.{k}": v for k, v in u.changed.items()}, step=u.cycle)
    # how many answers came from the cache is bookkeeping, not a result: a first run records, a second replays
    run.set_tags({"llm.cache_hits": sum(u.cached for u in updates), "llm.model": controller.regulator.model})
    final = controller.regulator.editable.values(controller.mpc.params)
    return {"adapt_instructions": len(updates), "adapt_applied": sum(bool(u.changed) for u in updates),
            "adapt_rejected": sum(bool(u.gate.get("rejected")) for u in updates),
            "adapt_errors": sum(u.error is not None for u in updates),
            "adapt_dropped_keys": sum(len(u.dropped) for u in updates), "llm_model": controller.regulator.model,
            **{f"lambda_final.{n}": v for n, v in final.items()}}


def run_episode(cfg: DictConfig, out_dir: Path, run: MlflowRun,
                terrain_cfg: DictConfig | None = None) -> tuple[dict[str, Scalar], dict, Terrain]:
    """(metrics, the episode log's arrays, the terrain) on ``terrain_cfg`` (default ``cfg.terrain``);
    writes episode.npz, imu.npz, episode.rrd, and for the adaptive controller adaptation.jsonl."""
    episode_seed = int(cfg.seed) + int(cfg.repeat)  # a repeat varies sensor noise and start pose, not the model
    terrain = build_terrain(terrain_cfg if terrain_cfg is not None else cfg.terrain, float(cfg.sim.sensing.d_m),
                            np.random.default_rng(episode_seed))
    controller = make_controller(cfg)
    mpc = controller.mpc if isinstance(controller, AdaptiveNmpc) else controller
    steps = round(float(cfg.sim.timeout_s) / float(cfg.sim.control_dt))
    with Episode(cfg.sim, cfg.robot, terrain, episode_seed) as episode, \
            rerun_recording(out_dir, "episode", run, views=recording.views()) as rec:
        obs = episode.reset()
        recording.log_scene(rec, episode)
        t0 = time.process_time()
        with tqdm(total=steps, desc=f"{cfg.controller.name} on {terrain.name}", unit="step") as bar:
            while not episode.done:
                u = controller(obs)
                obs = episode.step(u)
                recording.log_step(rec, episode, obs, u)
                if isinstance(controller, AdaptiveNmpc) and controller.frozen:
                    recording.log_update(rec, controller.updates[-1])
                elif isinstance(mpc, NeuralMpc):
                    recording.log_plan(rec, mpc)
                bar.update()
        cpu = time.process_time() - t0
        recording.log_imu(rec, episode.log)
        log = episode.log.arrays()
        np.savez_compressed(out_dir / "episode.npz", **{k: log[k] for k in (
            "t", "state", "command", "height_sequence", "history", "rates", "chassis_impulse")})
        write_sim_log(out_dir / "imu.npz", log["imu_t"], log["imu"][:, :3], log["imu"][:, 3:], log["true_speed"])
        success, tipped, sim_t = episode.success, episode.tipped, episode.t
    metrics: dict[str, Scalar] = {
        "controller": cfg.controller.name, "terrain": terrain.name, "seed": int(cfg.seed), "repeat": int(cfg.repeat),
        "success": success,
        "tipped": tipped,
        "sim_time_s": sim_t,
        "final_x": float(log["state"][-1, 0]), "goal_x": terrain.goal_x,
        **{f"terrain_{k}": v for k, v in terrain.params.items()},
        **raw_indicators(episode.log, float(cfg.sim.impact_impulse)),
        "wall_real_time_factor": sim_t / max(cpu, 1e-9),
    }
    if success:
        metrics["time_to_goal_s"] = sim_t
    metrics["penalty_physical"] = run_penalty(metrics, dict(cfg.compare.scales))
    metrics["sweep_objective"] = metrics["penalty_physical"] + float(cfg.compare.failure_cost) * (not success)
    if isinstance(controller, AdaptiveNmpc):
        controller.regulator.close()
        metrics |= adaptation_metrics(controller, out_dir, run)
    if isinstance(mpc, NeuralMpc):
        st = mpc.stats
        metrics |= {"solver_failures": st.failures, "safe_stops": st.safe_stops, "cycles": len(st.solve_ms),
                    "wall_solve_ms_median": float(np.median(st.solve_ms)),
                    "wall_solve_ms_p99": float(np.percentile(st.solve_ms, 99))}
    return metrics, log, terrain
