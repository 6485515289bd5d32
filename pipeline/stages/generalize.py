"""Stage ``generalize`` (Sec. V-E, Fig. 7): one episode on the multi-height course, no retraining.

``python -m pipeline stage=generalize [controller=nmpc_adaptive|nmpc_fixed|ppo|geometric]``
The episode as in ``stage=control``, on ``generalize.course`` (the multi-height terrain); then the
course is split at the middle of each gap into one segment per block height, and each segment gets
passed / not, its raw indicators (IMU samples while the robot's centre is in the segment) and
eq. 20's penalties in the physical normalisation (``compare.scales``; a single method has nothing
to min–max against). ``generalize.png``: the COM path over the terrain, flipper angles and pitch
against x, per height, and λ's language-guided updates for the adaptive controller.
"""

import itertools
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from omegaconf import DictConfig

from pipeline.metrics.indicators import indicator_signals
from pipeline.metrics.penalties import physical_terms
from pipeline.results import Scalar, write_text
from pipeline.sim.terrain import Terrain
from pipeline.stages.episode import run_episode
from pipeline.tracking.mlflow import MlflowRun


def segments(terrain: Terrain) -> list[tuple[float, float, float, float]]:
    """(height, block end, segment start, segment end) per block, split at the middle of each gap."""
    blocks = terrain.boxes()
    cuts = [-np.inf, *[(b[1] + nxt[0]) / 2 for b, nxt in itertools.pairwise(blocks)], np.inf]
    return [(h, end, cuts[i], cuts[i + 1]) for i, (_, end, h) in enumerate(blocks)]


def per_height(log: dict, terrain: Terrain, margin: float, scales: dict[str, float]) -> list[dict[str, float]]:
    x_imu = np.interp(log["imu_t"], log["t"], log["state"][:, 0])
    raw = indicator_signals(log)
    rows = []
    for h, end, lo, hi in segments(terrain):
        inside = (x_imu >= lo) & (x_imu < hi)
        row = {"height_m": h, "passed": bool(log["state"][:, 0].max() > end + margin), "samples": int(inside.sum()),
               "reached": bool(inside.any())}
        if row["reached"]:
            row |= {k: float(v[inside].max()) for k, v in raw.items()}
            row |= physical_terms(row, scales)
        else:  # the robot never got there: no indicator to report (null in per_height.json, "–" in the report)
            row |= dict.fromkeys([*raw, "stability_physical", "swing_physical", "shock_physical",
                                  "aggregate_physical"])
        rows.append(row)
    return rows


def figure(log: dict, terrain: Terrain, rows: list[dict], updates: list[dict], path: Path, title: str) -> None:
    x = log["state"][:, 0]
    n = 4 if updates else 3
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.3 * n), sharex=True)
    xs = np.linspace(terrain.edges[0], terrain.edges[-1], 800)
    axes[0].fill_between(xs, terrain.height(xs), color="0.8", step="mid", label="terrain")
    axes[0].plot(x, log["state"][:, 1], label="COM z")
    axes[0].set_ylabel("z (m)")
    axes[1].plot(x, np.degrees(log["state"][:, 3]), label="front flipper θ_f")
    axes[1].plot(x, np.degrees(log["state"][:, 4]), label="rear flipper θ_r")
    axes[1].set_ylabel("flipper (°)")
    axes[2].plot(x, np.degrees(log["state"][:, 2]), color="tab:red", label="pitch θ_p")
    axes[2].set_ylabel("pitch (°)")
    if updates:
        for name in ("v_ref", "W_pitch", "du_max"):
            at = [np.interp(u["t"], log["t"], x) for u in updates]
            axes[3].step([x[0], *at, x[-1]], [updates[0]["before"][name], *[u["after"][name] for u in updates],
                                              updates[-1]["after"][name]], where="post", label=name)
        axes[3].set_yscale("log")
        axes[3].set_ylabel("λ (language-guided)")
    for row, (_, _, lo, _) in zip(rows, segments(terrain), strict=True):
        for ax in axes:
            ax.axvline(max(lo, x.min()), color="0.6", lw=0.5)
        axes[0].text(min(max(lo, x.min()) + 0.05, x.max()), 0.02 + row["height_m"],
                     f"{100 * row['height_m']:.0f} cm {'✓' if row['passed'] else '✗'}", fontsize=8)
    for ax in axes:
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("x (m)")
    axes[-1].set_xlim(x.min() - 0.3, x.max() + 0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    result = run_episode(cfg, out_dir, run, cfg.generalize.course)
    metrics, log, terrain = result.metrics, result.log, result.terrain
    rows = per_height(log, terrain, float(cfg.generalize.margin_m), dict(cfg.compare.scales))
    write_text(out_dir / "per_height.json", json.dumps(rows, indent=1, allow_nan=False))
    updates = [u.as_dict() for u in getattr(result.controller, "updates", [])]  # the language-guided λ, if any
    figure(log, terrain, rows, updates, out_dir / "generalize.png",
           f"{cfg.controller.name} on the multi-height course (no retraining, initial λ as for every terrain)")
    for name in ("per_height.json", "generalize.png"):
        run.log_artifact(out_dir / name)
    for row in rows:
        key = f"height_{round(100 * row['height_m'])}cm"
        if not row["reached"]:
            metrics |= {f"{key}.passed": False, f"{key}.reached": False}
            continue
        metrics |= {f"{key}.passed": row["passed"], f"{key}.aggregate_physical": row["aggregate_physical"],
                    **{f"{key}.{k}": row[k] for k in ("stability_physical", "swing_physical", "shock_physical",
                                                      "max_abs_pitch", "max_abs_az")}}
    metrics["heights_passed"] = sum(r["passed"] for r in rows)
    return metrics
