"""The ablation's figures: per-step RMSE (paper Fig. 5) and prediction vs ground truth (Fig. 4)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

COLORS = {"1": "#d62728", "2": "#ff7f0e", "3": "#1f77b4", "kinematic": "#7f7f7f"}  # the leave-one-term-out
# variants ("3-over", …) are drawn thin in the next colours
PANELS = (("x", "(a) x (m)"), ("z", "(b) z (m)"), ("pitch", "(c) pitch (rad)"),
          (("front_flipper", "rear_flipper"), "(d) flipper angles (rad)"))


def variant_name(v: str) -> str:
    """An ablation variant in words: "1" → "Type 1"; "3-over" → "Type 3 w/o L_over" (a leave-one-term-out
    row); "3+kinematic" → "Type 3, kinematic flippers" (``model.flippers``); "kinematic" → commanded kinematics."""
    if v == "kinematic":
        return "commanded kinematics"
    base, _, flippers = v.partition("+")
    base, _, term = base.partition("-")
    return f"Type {base}" + (f" w/o L_{term}" if term else "") + (f", {flippers} flippers" if flippers else "")


def plot_rmse(rmse: dict, horizon: int, path: Path) -> Path:
    """rmse[label][component] = {"mean": (H,), "ci90": (H, 2)}; labels: loss types "1".."3", the
    leave-one-term-out variants ("3-over", …), the flipper modes ("3+kinematic", …) and "kinematic"."""
    j = np.arange(1, horizon + 1)
    extra = iter(("#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf"))
    colors = {label: COLORS.get(label) or next(extra) for label in rmse}
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8), constrained_layout=True)
    for ax, (comp, title) in zip(axes, PANELS, strict=True):
        for label, per_comp in rmse.items():
            main = label in COLORS
            for c, style in zip(comp if isinstance(comp, tuple) else (comp,), ("-", "--"), strict=False):
                mean, ci = np.asarray(per_comp[c]["mean"]), np.asarray(per_comp[c]["ci90"])
                name = variant_name(label)
                if isinstance(comp, tuple):
                    name += " front" if style == "-" else " rear"
                ax.plot(j, mean, style, color=colors[label], label=name, lw=1.6 if main else 0.9)
                if main:
                    ax.fill_between(j, ci[:, 0], ci[:, 1], color=colors[label], alpha=0.18, lw=0)
        ax.set_title(title)
        ax.set_xlabel("prediction step j")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("test RMSE (mean over seeds, 90 % CI)")
    axes[3].legend(fontsize=7, ncol=2)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_trajectories(samples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], path: Path) -> Path:
    """samples[type] = (pred (3, H, 5), truth (3, H, 5), start (3, 5)): x–z paths with pitch ticks."""
    fig, axes = plt.subplots(3, 3, figsize=(11, 9), constrained_layout=True)
    for r, (loss_type, (pred, truth, start)) in enumerate(samples.items()):
        for c in range(3):
            ax = axes[r, c]
            for traj, color, name in ((truth[c], "#c00000", "ground truth"), (pred[c], "#1f5fbf", "prediction")):
                xs = np.concatenate([[start[c, 0]], traj[:, 0]])
                zs = np.concatenate([[start[c, 1]], traj[:, 1]])
                ax.plot(xs, zs, "o-", color=color, ms=3, lw=1.4, label=name)
                ax.quiver(traj[:, 0], traj[:, 1], np.cos(traj[:, 2]), np.sin(traj[:, 2]), color=color,
                          angles="xy", scale=25, width=0.004, alpha=0.6)
            ax.set_title(f"Type {loss_type}, window {c + 1}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            if r == 2:
                ax.set_xlabel("x (m)")
            if c == 0:
                ax.set_ylabel("z (m)")
    axes[0, 0].legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
