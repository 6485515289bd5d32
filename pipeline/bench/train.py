"""bench=train: wall time to train f_θ to convergence (early stopping) on the configured dataset.

Target ≤ 60 s on the CPU for the 5k-sample dataset. A dataset missing from the store is generated
first (not timed).
"""

import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from pipeline.errors import InputError
from pipeline.kinematics import dataset as ds
from pipeline.kinematics.training import NetworkSpec, train
from pipeline.stages.datagen import generate

Row = tuple[str, float | int | str, str]


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | bool], list[Row]]:
    torch.set_num_threads(int(cfg.model.train.threads))
    try:
        data = ds.DataSpec.from_config(cfg).load()
    except InputError:
        path = ds.DataSpec.from_config(cfg).store_path
        path.parent.mkdir(parents=True, exist_ok=True)
        data = ds.load(ds.save(generate(cfg), path))
    tr, te = data.train_validation()
    t0 = time.perf_counter()
    spec = NetworkSpec.from_config(cfg.model)
    _, result = train(spec, tr, te, int(cfg.seed), spec.loss_type)
    wall = time.perf_counter() - t0
    s = result["summary"]
    converged = s["epochs"] < int(cfg.model.train.max_epochs)
    target = float(cfg.bench.target_s)
    metrics = {"samples_train": tr.n, "epochs": s["epochs"], "converged": converged,
               "best_val_fit": s["best_val_fit"], "wall_training_s": wall, "wall_s_per_epoch": wall / s["epochs"],
               "wall_target_s": target, "wall_meets_target": bool(converged and wall <= target)}
    rows: list[Row] = [("training samples", tr.n, ""), ("epochs (early-stopped)", f"{s['epochs']} ({converged})", ""),
                       ("best held-out fit", s["best_val_fit"], "normalised MSE"),
                       ("training", wall, f"s (target ≤ {target:g})")]
    return metrics, rows
