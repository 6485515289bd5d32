"""Stage ``train_ppo``: the PPO baseline (Sec. V-D) within the step budget ``ppo.total_steps``, then
read against chance and against the geometric controller.

``python -m pipeline stage=train_ppo [ppo=ftr] [ppo.total_steps=…]`` → ``.models/ppo/<hash>/ppo.zip``
(found again by ``controller=ppo``), checkpoints, ``learning_curve.png``; the curve is in MLflow.
Evaluation (``ppo.evaluation``): the trained policy, a uniform random policy and the geometric
controller (its flipper rates as the env's action, the env's fixed speed) play the same env seeds on
the training terrains (geometry drawn as in training) and on ``ppo.held_out`` (riser, tread and height
outside every training draw) → ``evaluation.json`` and the rows of the report's PPO table.
"""

import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from omegaconf import DictConfig

from pipeline import derived_seed
from pipeline.baselines.ppo import LoadedPolicy, PolicyStore, PpoSpec, RandomPolicy, evaluate, train
from pipeline.control.geometric import GeometricController
from pipeline.progress import Progress
from pipeline.results import Scalar, write_text
from pipeline.sim.episode import Observation
from pipeline.sim.gym_env import PolicyInterface
from pipeline.sim.specs import GymEnvSpec
from pipeline.stages import spawn_pool
from pipeline.tracking.mlflow import MlflowRun


class GeometricPolicy:
    """The geometric controller's flipper rates as the env's action (the env keeps its fixed speed)."""

    def __init__(self, cfg: DictConfig):
        self.controller = GeometricController.from_config(cfg.data.driver, cfg.robot, float(cfg.sim.sensing.d_m))
        self.rate = float(cfg.robot.limits.flipper_rate)

    def __call__(self, last: Observation, _obs: np.ndarray, _rng: np.random.Generator) -> np.ndarray:
        return np.clip(self.controller(last)[1:] / self.rate, -1.0, 1.0).astype(np.float32)


def evaluation(cfg: DictConfig) -> list[dict]:
    """Every (policy, geometry set, terrain, seed) episode; the same seeds for every policy (paired)."""
    e = cfg.ppo.evaluation
    seeds = [derived_seed(int(cfg.seed), f"ppo_evaluation_{i}") for i in range(int(e.episodes))]
    env = GymEnvSpec.from_config(cfg)
    policies = {"ppo": LoadedPolicy(PolicyStore.from_config(cfg).policy),
                "random": RandomPolicy(PolicyInterface(env).action_space),
                "geometric": GeometricPolicy(cfg)}
    jobs, keys = [], []
    for geometry in ("training", "held_out"):
        group = "terrains" if geometry == "training" else geometry
        for name, terrain in cfg.ppo[group].items():
            spec = GymEnvSpec.from_config(cfg, terrain, f"ppo.{group}.{name}")
            for seed in seeds:
                for policy, fn in policies.items():
                    jobs.append((spec, name, seed, fn))
                    keys.append({"policy": policy, "geometry": geometry})
    rows = []
    with Progress(len(jobs), "train_ppo: evaluation", "episode") as bar, \
            spawn_pool(int(e.workers)) as pool:
        for key, row in zip(keys, pool.imap(evaluate, jobs), strict=True):  # in job order, whatever the timing
            bar.update()
            rows.append(key | row)
    return rows


def summarise(rows: list[dict]) -> dict[str, dict[str, dict[str, float]]]:
    """{geometry: {policy: mean return, success rate, tipped rate, episodes}}."""
    out: dict = {}
    for r in rows:
        out.setdefault(r["geometry"], {}).setdefault(r["policy"], []).append(r)
    return {g: {p: {"return_mean": float(np.mean([r["return"] for r in rs])),
                    "return_std": float(np.std([r["return"] for r in rs])),
                    "success_rate": float(np.mean([r["success"] for r in rs])),
                    "tipped_rate": float(np.mean([r["tipped"] for r in rs])), "episodes": len(rs)}
                for p, rs in by_policy.items()} for g, by_policy in out.items()}


def plot_curve(curve: list[dict[str, float]], baselines: dict[str, dict[str, float]], path: Path) -> None:
    """Return and success against steps, with the random policy's and the geometric controller's levels."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    steps = [c["timesteps"] for c in curve]
    axes[0].plot(steps, [c["ppo.ep_return_mean"] for c in curve], label="PPO (last 20 training episodes)")
    axes[1].plot(steps, [c["ppo.success_rate"] for c in curve], label="PPO (last 20 training episodes)")
    for (name, b), color in zip(baselines.items(), ("tab:gray", "tab:green"), strict=False):
        axes[0].axhline(b["return_mean"], ls="--", color=color, label=f"{name} (evaluation)")
        axes[1].axhline(b["success_rate"], ls="--", color=color, label=f"{name} (evaluation)")
    axes[0].set(xlabel="environment steps", ylabel="mean episode return")
    axes[1].set(xlabel="environment steps", ylabel="success rate", ylim=(-0.05, 1.05))
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = train(PpoSpec.from_config(cfg), run)
    wall = time.perf_counter() - t0
    curve = result.pop("curve")
    rows = evaluation(cfg)
    summary = summarise(rows)
    write_text(out_dir / "evaluation.json", json.dumps({"summary": summary, "episodes": rows}, indent=1))
    run.log_artifact(out_dir / "evaluation.json")
    if curve:
        baselines = {p: summary["training"][p] for p in ("random", "geometric")}
        plot_curve(curve, baselines, out_dir / "learning_curve.png")
        run.log_artifact(out_dir / "learning_curve.png")
    metrics: dict[str, Scalar] = {**result, "wall_train_s": wall, "wall_steps_per_s": result["timesteps"] / wall,
                                  "net_arch": "x".join(map(str, cfg.ppo.net_arch))}
    for geometry, by_policy in summary.items():
        for policy, s in by_policy.items():
            metrics |= {f"eval.{geometry}.{policy}.{k}": v for k, v in s.items()}
    return metrics
