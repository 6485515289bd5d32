"""bench=sim: simulated seconds per CPU second of one process (``wall_real_time_factor``).

The geometric controller on ``stairs_up`` (default geometry), without the Rerun recording: the
episode loop as datagen and the controller comparisons run it. Target ≥ 20×.
"""

import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from pipeline.control.geometric import GeometricController
from pipeline.progress import progress_iter
from pipeline.sim.bullet import p
from pipeline.sim.episode import Episode
from pipeline.sim.loop import drive
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain

Row = tuple[str, float | int | str, str]


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | bool], list[Row]]:
    b = cfg.bench
    d_m = float(cfg.sim.sensing.d_m)
    sim_s = cpu_s = physics_s = 0.0
    successes = steps = 0
    for k in progress_iter(range(int(b.episodes)), "episodes", "episode"):
        terrain = build_terrain(TerrainSpec.from_config(cfg.terrain), d_m, np.random.default_rng(int(cfg.seed) + k))
        controller = GeometricController.from_config(cfg.controller, cfg.robot, d_m)
        with Episode.from_config(cfg, terrain, int(cfg.seed) + k) as ep:
            obs = ep.reset()
            t0 = time.process_time()
            drive(ep, controller, obs)
            cpu_s += time.process_time() - t0
            sim_s += ep.t
            successes += ep.success
            steps += ep.steps * ep.substeps
            # the physics share: the same number of bare stepSimulation calls from this state
            t1 = time.process_time()
            for _ in range(int(b.physics_probe_steps)):
                p.stepSimulation(physicsClientId=ep.client)
            physics_s += (time.process_time() - t1) / int(b.physics_probe_steps) * ep.steps * ep.substeps
    rtf = sim_s / cpu_s
    metrics = {"episodes": int(b.episodes), "successes": successes, "sim_time_s": sim_s,
               "physics_steps": steps, "wall_cpu_s": cpu_s, "wall_real_time_factor": rtf,
               "wall_physics_share": min(physics_s / cpu_s, 1.0), "wall_ms_per_physics_step": physics_s / steps * 1e3,
               "wall_target_real_time_factor": float(b.target_rtf),
               "wall_meets_target": bool(rtf >= float(b.target_rtf))}
    rows: list[Row] = [("episodes (successes)", f"{int(b.episodes)} ({successes})", ""),
                       ("simulated time", sim_s, "s"), ("CPU time", cpu_s, "s"),
                       ("real-time factor", rtf, f"× (target ≥ {b.target_rtf:g})"),
                       ("physics step (probe)", physics_s / steps * 1e3, "ms"),
                       ("physics share of CPU time (probe)", min(physics_s / cpu_s, 1.0), "")]
    return metrics, rows
