"""Stage ``ablation``: the loss ablation of Sec. V-C (Figs. 4–5).

Train loss Types 1, 2, 3 for every seed in ``ablation.seeds``; evaluate each on the held-out
episodes with the window protocol (H = ``ablation.horizon``); add the commanded-kinematics
reference; write the per-step RMSE table (CSV), ``metrics.json`` (``rmse_<component>_step<j>_type<n>``
means over seeds, ``..._std`` beside them, ``..._kinematic``) and the two figures.
"""

import csv
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from pipeline.kinematics.dataset import for_config
from pipeline.kinematics.evaluation import per_step_rmse, rollout, windows
from pipeline.kinematics.figures import plot_rmse, plot_trajectories
from pipeline.kinematics.training import train
from pipeline.params import STATE_NAMES
from pipeline.progress import progress_iter
from pipeline.results import Scalar
from pipeline.tracking.mlflow import MlflowRun


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    torch.set_num_threads(int(cfg.model.train.threads))
    a = cfg.ablation
    data = for_config(cfg)
    train_data, test_data = data.train_test()
    dt, horizon = float(data.card["control_dt"]), int(a.horizon)
    types, seeds = [int(t) for t in a.types], [int(s) for s in a.seeds]
    per_run: dict[int, list[dict[str, np.ndarray]]] = {t: [] for t in types}
    first_models = {}
    jobs = [(t, s) for t in types for s in seeds]
    for loss_type, seed in progress_iter(jobs, "ablation: train + evaluate", "model"):
        model, result = train(cfg.model, train_data, test_data, seed, loss_type)
        per_run[loss_type].append(per_step_rmse(test_data, model.predict, horizon, dt))
        run.log_metrics({f"best_val_fit_type{loss_type}_seed{seed}": result["summary"]["best_val_fit"],
                         f"epochs_type{loss_type}_seed{seed}": result["summary"]["epochs"]})
        first_models.setdefault(loss_type, model)
    kinematic = per_step_rmse(test_data, None, horizon, dt)

    rmse: dict = {t: {c: (np.mean([r[c] for r in runs], 0), np.std([r[c] for r in runs], 0)) for c in STATE_NAMES}
                  for t, runs in per_run.items()}
    rmse["kinematic"] = {c: (kinematic[c], np.zeros(horizon)) for c in STATE_NAMES}
    metrics: dict[str, Scalar] = {"test_windows": len(windows(test_data, horizon)), "horizon": horizon,
                                  "seeds": len(seeds)}
    rows = []
    for label, per_comp in rmse.items():
        suffix = f"type{label}" if label != "kinematic" else "kinematic"
        for c, (mean, std) in per_comp.items():
            for j in range(horizon):
                metrics[f"rmse_{c}_step{j + 1}_{suffix}"] = float(mean[j])
                if label != "kinematic":
                    metrics[f"rmse_{c}_step{j + 1}_{suffix}_std"] = float(std[j])
                rows.append({"method": suffix, "component": c, "step": j + 1, "rmse_mean": float(mean[j]),
                             "rmse_std": float(std[j])})
    with (out_dir / "rmse_per_step.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    # Fig. 4 analogue: three windows drawn with the seed, prediction of each type's first-seed model
    w = np.stack(windows(test_data, horizon))
    pick = w[np.sort(np.random.default_rng(int(cfg.seed)).choice(len(w), 3, replace=False))]
    samples = {}
    for t, model in first_models.items():
        pred, truth = rollout(test_data, pick, model.predict, dt)
        samples[t] = (pred, truth, test_data.arrays["state"][pick[:, 0]])
    figures = [plot_rmse(rmse, horizon, out_dir / "rmse_per_step.png"),
               plot_trajectories(samples, out_dir / "trajectories_3x3.png")]
    for f in [*figures, out_dir / "rmse_per_step.csv"]:
        run.log_artifact(f, "ablation")
    return metrics
