"""Stage ``datagen``: perturbed geometric-controller episodes → the kinematics dataset (Sec. V-B).

Writes ``dataset.npz`` and ``dataset_card.json`` to the job directory and the same file into the
dataset store (``data.store/<hash>.npz``), where ``stage=train`` and ``stage=ablation`` find the
dataset their config describes.
"""

import json
import time
from pathlib import Path

from omegaconf import DictConfig
from tqdm import tqdm

from pipeline.kinematics import dataset as ds
from pipeline.results import Scalar
from pipeline.tracking.mlflow import MlflowRun


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    t0 = time.perf_counter()
    with tqdm(total=int(cfg.data.samples), desc="datagen", unit="sample") as bar:
        data = ds.generate(cfg, progress=bar.update)
    wall = time.perf_counter() - t0
    path = ds.save(data, out_dir / "dataset.npz")
    (out_dir / "dataset_card.json").write_text(json.dumps(data.card, indent=2, sort_keys=True) + "\n")
    store = ds.store_path(cfg)
    store.parent.mkdir(parents=True, exist_ok=True)
    ds.save(data, store)
    run.log_artifact(out_dir / "dataset_card.json")
    run.log_artifact(path, "dataset")
    run.set_tags({"dataset.hash": data.card["dataset_hash"], "dataset.store": str(store)})
    card = data.card
    return {"samples": card["samples"], "episodes": card["episodes"], "test_episodes": len(card["test_episodes"]),
            "test_samples": int(data.arrays["is_test"].sum()), "dataset_hash": card["dataset_hash"],
            **{f"samples_{k}": v for k, v in card["samples_per_terrain"].items()},
            "wall_generation_s": wall, "wall_samples_per_s": card["samples"] / wall}
