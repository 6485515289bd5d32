"""Stage ``train``: fit f_θ on the dataset this config describes (Sec. V-B), export it for the MPC.

Reads the dataset from the store (``stage=datagen`` wrote it) or ``data.path``; trains on its training
episodes, early-stopped on the validation episodes; writes ``model/{model.pt, model.onnx, weights.npz,
card.json}`` and the same into ``model.store/<hash>/``; logs every epoch to MLflow. ``val_score``
(``horizon_score`` on the validation windows) is what ``+experiment=loss_search`` minimises.
"""

import json
import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from pipeline.kinematics import dataset as ds
from pipeline.kinematics.evaluation import horizon_score, per_step_rmse
from pipeline.kinematics.model import export
from pipeline.kinematics.training import NetworkSpec, train
from pipeline.kinematics.weights import ModelStore
from pipeline.progress import Progress
from pipeline.results import Scalar, replace_dir, write_text
from pipeline.tracking.mlflow import MlflowRun


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    torch.set_num_threads(int(cfg.model.train.threads))
    data = ds.DataSpec.from_config(cfg).load()
    train_data, val_data = data.train_validation()
    t0 = time.perf_counter()
    with Progress(int(cfg.model.train.max_epochs), "train", "epoch") as bar:
        def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
            run.log_metrics(metrics, step=epoch)
            bar.set(epoch + 1, val_fit=f"{metrics['val_fit']:.4f}")

        spec = NetworkSpec.from_config(cfg.model)
        model, result = train(spec, train_data, val_data, int(cfg.seed), spec.loss_type, on_epoch)
        s = result["summary"]
        bar.close(f"{s['epochs']} epochs, best val_fit {s['best_val_fit']:.4f}"
                  + (" (early stop)" if s["epochs"] < int(cfg.model.train.max_epochs) else ""))
    wall = time.perf_counter() - t0
    files = export(model, result["meta"], out_dir / "model")
    store = ModelStore.from_config(cfg)
    card = {**result["meta"], **result["summary"], "model_hash": store.hash}
    write_text(out_dir / "model" / "card.json", json.dumps(card, indent=2, sort_keys=True) + "\n")
    replace_dir(out_dir / "model", store.directory)  # swapped in whole: a reader never sees half a model
    for f in [*files, out_dir / "model" / "card.json"]:
        run.log_artifact(f, "model")
    horizon = int(cfg.ablation.horizon)
    dt = float(data.card["control_dt"])
    rmse = per_step_rmse(val_data, model.predict, horizon, dt)
    return {"samples_train": train_data.n, "samples_validation": val_data.n, "epochs": card["epochs"],
            "best_val_fit": card["best_val_fit"], "first_train_loss": card["first_train_total"],
            "final_train_loss": card["final_train_total"], "model_hash": card["model_hash"],
            **{f"val_rmse_{c}_step{j}": float(v[j - 1]) for c, v in rmse.items() for j in (1, horizon)},
            "val_score": horizon_score(val_data, model.predict, horizon, dt),
            "wall_training_s": wall}
