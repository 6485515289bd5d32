"""Stage ``train``: fit f_θ on the dataset this config describes (Sec. V-B), export it for the MPC.

Reads the dataset from the store (``stage=datagen`` wrote it) or ``data.path``; writes
``model/{model.pt, model.onnx, weights.npz, card.json}`` and the same into ``model.store/<hash>/``;
logs every epoch to MLflow.
"""

import hashlib
import json
import shutil
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from pipeline.errors import InputError
from pipeline.kinematics import dataset as ds
from pipeline.kinematics.evaluation import per_step_rmse
from pipeline.kinematics.model import export
from pipeline.kinematics.training import train
from pipeline.results import Scalar
from pipeline.stages.datagen import store_path
from pipeline.tracking.mlflow import MlflowRun


def load_dataset(cfg: DictConfig) -> ds.Dataset:
    path = Path(cfg.data.path) if cfg.data.get("path") else store_path(cfg)
    if not path.exists():
        raise InputError(f"no dataset at {path}: run stage=datagen with this config first, or set data.path")
    return ds.load(path)


def model_hash(cfg: DictConfig, dataset_hash: str) -> str:
    text = json.dumps({"model": OmegaConf.to_container(cfg.model, resolve=True), "dataset": dataset_hash,
                       "seed": int(cfg.seed)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    torch.set_num_threads(int(cfg.model.train.threads))
    data = load_dataset(cfg)
    train_data, test_data = data.train_test()
    t0 = time.perf_counter()
    with tqdm(total=int(cfg.model.train.max_epochs), desc="train", unit="epoch") as bar:
        def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
            run.log_metrics(metrics, step=epoch)
            bar.update()
            bar.set_postfix(val_fit=f"{metrics['val_fit']:.4f}")

        model, result = train(cfg.model, train_data, test_data, int(cfg.seed), int(cfg.model.loss_type), on_epoch)
    wall = time.perf_counter() - t0
    files = export(model, result["meta"], out_dir / "model")
    card = {**result["meta"], **result["summary"], "model_hash": model_hash(cfg, data.card["dataset_hash"])}
    (out_dir / "model" / "card.json").write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    store = Path(cfg.model.store) / card["model_hash"]
    shutil.copytree(out_dir / "model", store, dirs_exist_ok=True)
    for f in [*files, out_dir / "model" / "card.json"]:
        run.log_artifact(f, "model")
    rmse = per_step_rmse(test_data, model.predict, 10, float(data.card["control_dt"]))
    return {"samples_train": train_data.n, "samples_test": test_data.n, "epochs": card["epochs"],
            "best_val_fit": card["best_val_fit"], "first_train_loss": card["first_train_total"],
            "final_train_loss": card["final_train_total"], "model_hash": card["model_hash"],
            **{f"rmse_{c}_step{j}": float(v[j - 1]) for c, v in rmse.items() for j in (1, 10)},
            "wall_training_s": wall}
