"""bench=nmpc: the NMPC's control cycle on recorded problems (target: median ≤ 1 ms, p99 ≤ 3 ms).

Problems are recorded from a closed loop of the RTI controller on ``stairs_up`` with the trained
model (model store). Then, on the same observations and warm starts:
- ``rti``: the fast path, a full cycle (references, feedforward, one SQP iteration, post-processing);
- ``sqp_converged``: the same problem iterated to convergence — the open-loop cost gap of the RTI
  solution against it, per problem;
- the cycle time of the fast path for hidden widths 64/128/256 (random weights: timing only).
"""

import copy
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from pipeline.control.nmpc import NeuralMpc, learned_model
from pipeline.kinematics.features import n_inputs
from pipeline.kinematics.model import ResidualMLP, export, weights_path
from pipeline.sim.episode import Episode
from pipeline.sim.terrain import build_terrain

Row = tuple[str, float | int | str, str]


def record(cfg: DictConfig, mpc: NeuralMpc, cycles: int) -> list[tuple[object, NeuralMpc]]:
    """(observation, controller state before its cycle) for the first ``cycles`` cycles."""
    out = []
    terrain = build_terrain(cfg.terrain, float(cfg.sim.sensing.d_m))
    with Episode(cfg.sim, cfg.robot, terrain, int(cfg.seed)) as ep:
        obs = ep.reset()
        for _ in tqdm(range(cycles), desc="record problems"):
            if ep.done:
                break
            out.append((obs, copy.deepcopy((mpc.u_prev, mpc.plan, mpc.predicted))))
            obs = ep.step(mpc(obs))
    return out


def replay(mpc: NeuralMpc, problems, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Cycle times (ms) and optimal costs of ``mpc`` on the recorded problems, each from its own state."""
    mpc.rti_iterations, mpc.deadline_ms = iterations, np.inf
    times, costs = [], []
    for obs, (u_prev, plan, predicted) in problems:
        mpc.u_prev, mpc.plan, mpc.predicted = u_prev.copy(), None if plan is None else plan.copy(), \
            None if predicted is None else predicted.copy()
        t0 = time.perf_counter()
        mpc(obs)
        times.append((time.perf_counter() - t0) * 1e3)
        costs.append(mpc.stats.cost[-1])
    return np.array(times), np.array(costs)


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | bool], list[Row]]:
    torch.set_num_threads(1)
    b = cfg.bench
    f, jac, meta = learned_model(weights_path(cfg))
    mpc = NeuralMpc(cfg.controller, cfg.robot, cfg.sim, f, jac)
    problems = record(cfg, mpc, int(b.cycles))
    rti_ms, rti_cost = replay(mpc, problems, 1)
    _, conv_cost = replay(mpc, problems, int(b.converged_iterations))
    ok = np.isfinite(rti_cost) & np.isfinite(conv_cost) & (conv_cost > 0)
    gap = (rti_cost[ok] - conv_cost[ok]) / conv_cost[ok]
    metrics: dict[str, float | int | bool] = {
        "problems": len(problems), "hidden": int(meta["hidden"]),
        "wall_cycle_ms_median": float(np.median(rti_ms)), "wall_cycle_ms_p99": float(np.percentile(rti_ms, 99)),
        "rti_cost_gap_mean": float(gap.mean()), "rti_cost_gap_p95": float(np.percentile(gap, 95)),
    }
    rows: list[Row] = [("recorded problems", len(problems), ""),
                       (f"rti cycle, hidden {meta['hidden']} (median / p99)",
                        f"{np.median(rti_ms):.2f} / {np.percentile(rti_ms, 99):.2f}", "ms (target ≤ 1 / ≤ 3)"),
                       ("open-loop cost gap rti vs converged SQP (mean / p95)",
                        f"{100 * gap.mean():.2f} / {100 * np.percentile(gap, 95):.2f}", "% (target ≤ 1)")]
    n_in = n_inputs(int(cfg.sim.sensing.n_m), int(cfg.sim.sensing.history))
    for width in b.widths:
        model = ResidualMLP(n_in, int(width), int(meta["blocks"]))
        rng = np.random.default_rng(0)
        model.set_normalisation(rng.normal(size=(64, n_in)), rng.normal(size=(64, 5)) * 0.02)
        export(model, {**meta, "hidden": int(width)}, out_dir / f"width_{width}")
        fw, jw, _ = learned_model(out_dir / f"width_{width}" / "weights.npz")
        times, _ = replay(NeuralMpc(cfg.controller, cfg.robot, cfg.sim, fw, jw), problems, 1)
        metrics[f"wall_cycle_ms_median_hidden{width}"] = float(np.median(times))
        metrics[f"wall_cycle_ms_p99_hidden{width}"] = float(np.percentile(times, 99))
        rows.append((f"rti cycle, random hidden {width} (median / p99)",
                     f"{np.median(times):.2f} / {np.percentile(times, 99):.2f}", "ms"))
    return metrics, rows
