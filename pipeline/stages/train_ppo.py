"""Stage ``train_ppo``: the PPO baseline (Sec. V-D) within the step budget ``ppo.total_steps``.

``python -m pipeline stage=train_ppo [ppo.total_steps=…]`` → ``.models/ppo/<hash>/ppo.zip`` (found
again by ``controller=ppo``), checkpoints, ``learning_curve.png``; the curve is in MLflow.
"""

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from omegaconf import DictConfig

from pipeline.baselines.ppo import train
from pipeline.results import Scalar
from pipeline.tracking.mlflow import MlflowRun


def plot_curve(curve: list[dict[str, float]], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    steps = [c["timesteps"] for c in curve]
    axes[0].plot(steps, [c["ppo.ep_return_mean"] for c in curve])
    axes[0].set(xlabel="environment steps", ylabel="mean episode return (last 20)")
    axes[1].plot(steps, [c["ppo.success_rate"] for c in curve])
    axes[1].set(xlabel="environment steps", ylabel="success rate (last 20)", ylim=(-0.05, 1.05))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = train(cfg, run)
    wall = time.perf_counter() - t0
    curve = result.pop("curve")
    if curve:
        plot_curve(curve, out_dir / "learning_curve.png")
        run.log_artifact(out_dir / "learning_curve.png")
    return {**result, "wall_train_s": wall, "wall_steps_per_s": result["timesteps"] / wall}
