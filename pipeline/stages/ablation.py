"""Stage ``ablation``: the loss ablation of Sec. V-C (Table I, Figs. 4–5) on three disjoint splits.

Splits, by episode: *train* and *validation* are the dataset's (``data.validation_fraction``; validation
early-stops every model, and chose the loss weights, ``+experiment=loss_search``); *test* is a dataset of
its own episodes (``ablation.test``: the same terrains and driver, another seed), generated here when
the store lacks it and scored once. Every variant (Types 1–3, Type 3 without each term of
``ablation.leave_one_out``, all the paper's learned f_θ whatever ``model.flippers`` says, and the config's
loss type with each flipper mode of ``ablation.flippers``: the learned f_θ composed with the servo's
kinematics) is trained with the config's
``model.loss`` for every seed, in
``ablation.workers`` processes of one torch thread each (so the numbers do not depend on the worker
count). Per variant, component and step j: mean and std over seeds of the test-window RMSE, and a 90 %
interval from a bootstrap over test windows (the same resamples for every variant, so differences are
paired). Writes ``ablation.json``, the per-step CSV, ``metrics.json`` and the two figures.
"""

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from pipeline import derived_seed
from pipeline.kinematics import dataset as ds
from pipeline.kinematics.dataset import Dataset
from pipeline.kinematics.evaluation import rollout, windows
from pipeline.kinematics.figures import plot_rmse, plot_trajectories
from pipeline.kinematics.training import NetworkSpec, train
from pipeline.metrics.statistics import bounds, interval, resample_indices
from pipeline.params import STATE_NAMES
from pipeline.progress import Progress
from pipeline.results import Scalar, atomic_path, write_text
from pipeline.stages import spawn_pool
from pipeline.stages.datagen import generate
from pipeline.tracking.mlflow import MlflowRun


def test_config(cfg: DictConfig) -> DictConfig:
    """The test set's data config: the dataset's terrains and driver, ``ablation.test.samples`` steps, its own seed."""
    out = cfg.copy()
    out.seed = derived_seed(int(cfg.seed), "ablation_test")
    out.data.samples = int(cfg.ablation.test.samples)
    out.data.path = None
    return out


def test_dataset(cfg: DictConfig) -> Dataset:
    """Every episode of the test dataset (generated into the store when absent)."""
    tcfg = test_config(cfg)
    path = ds.DataSpec.from_config(tcfg).store_path
    if path.exists():
        return ds.load(path)
    with Progress(int(tcfg.data.samples), "ablation: test episodes", "sample") as bar:
        data = generate(tcfg, progress=bar.update)
        bar.close(f"{data.card['episodes']} episodes")
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save(data, path)
    return data


def _fit(job: tuple) -> tuple[str, int, object, dict, np.ndarray]:
    """One variant × seed in a worker: (variant, seed, model, summary, squared test errors (W, H, 5)).
    A variant is a loss type ("3", "3-over") of the paper's learned f_θ and, after "+", the flippers' mode it
    trains with instead."""
    network, train_data, val_data, test_data, rows, seed, variant = job
    torch.set_num_threads(1)
    loss_type, _, flippers = variant.partition("+")
    model, result = train(replace(network, flippers=flippers or "learned"), train_data, val_data, seed, loss_type)
    pred, truth = rollout(test_data, rows, model.predict, float(test_data.card["control_dt"]))
    return variant, seed, model, result["summary"], (pred - truth) ** 2


def _suffix(variant: str) -> str:
    """A variant in metric names (MLflow's have no "+"): "3" → type3, "3+residual" → type3_residual_flippers."""
    if variant == "kinematic":
        return variant
    loss_type, _, flippers = variant.partition("+")
    return f"type{loss_type}" + (f"_{flippers}_flippers" if flippers else "")


def bootstrap_rmse(sq: dict[str, list[np.ndarray]], resamples: int, seed: int) -> dict[str, np.ndarray]:
    """{variant: (B, H, 5)} RMSE, mean over seeds, for B resamples of the test windows (shared by all)."""
    idx = resample_indices(np.zeros(next(iter(sq.values()))[0].shape[0]), resamples, seed)
    return {v: np.mean([np.sqrt(e[idx].mean(1)) for e in runs], 0) for v, runs in sq.items()}


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    a = cfg.ablation
    data = ds.DataSpec.from_config(cfg).load()
    train_data, val_data = data.train_validation()
    test_data = test_dataset(cfg)
    dt, horizon = float(test_data.card["control_dt"]), int(a.horizon)
    rows = np.stack(windows(test_data, horizon))
    variants = [str(t) for t in a.types] + [f"3-{term}" for term in a.leave_one_out] + \
        [f"{cfg.model.loss_type}+{mode}" for mode in a.flippers]
    seeds = [int(s) for s in a.seeds]
    network = NetworkSpec.from_config(cfg.model)
    jobs = [(network, train_data, val_data, test_data, rows, s, v) for v in variants for s in seeds]
    sq: dict[str, list[np.ndarray]] = {v: [] for v in variants}
    first_models = {}
    with Progress(len(jobs), "ablation: train + score", "model") as bar, \
            spawn_pool(int(a.workers)) as pool:
        for variant, seed, model, summary, err in pool.imap(_fit, jobs):  # in job order, whatever the timing
            bar.update()
            sq[variant].append(err)
            first_models.setdefault(variant, model)
            run.log_metrics({f"best_val_fit_{_suffix(variant)}_seed{seed}": summary["best_val_fit"],
                             f"epochs_{_suffix(variant)}_seed{seed}": summary["epochs"]})
    pred, truth = rollout(test_data, rows, None, dt)
    sq["kinematic"] = [(pred - truth) ** 2]

    boot = bootstrap_rmse(sq, int(a.bootstrap.resamples), int(cfg.seed))
    per_seed = {v: np.sqrt(np.stack(runs).mean(1)) for v, runs in sq.items()}  # (seeds, H, 5)
    table: dict = {}
    for v in sq:
        lo, hi = bounds(boot[v])
        table[v] = {c: {"mean": per_seed[v].mean(0)[:, i].tolist(), "std": per_seed[v].std(0)[:, i].tolist(),
                        "ci90": [[float(x), float(y)] for x, y in zip(lo[:, i], hi[:, i], strict=True)]}
                    for i, c in enumerate(STATE_NAMES)}
    # paired step-H differences against Type 3 (negative: the variant predicts better than Type 3)
    vs_type3 = {v: {c: {"mean": float(per_seed[v].mean(0)[-1, i] - per_seed["3"].mean(0)[-1, i]),
                        "ci90": interval(boot[v][:, -1, i] - boot["3"][:, -1, i])}
                    for i, c in enumerate(STATE_NAMES)} for v in sq if v != "3"}
    card = data.card
    splits = {"train": {"episodes": len(np.unique(train_data.arrays["episode"])), "samples": train_data.n},
              "validation": {"episodes": len(np.unique(val_data.arrays["episode"])), "samples": val_data.n},
              "test": {"episodes": int(test_data.card["episodes"]), "samples": test_data.n,
                       "seed": int(test_data.card["seed"]), "dataset_hash": test_data.card["dataset_hash"]},
              "train_validation_dataset_hash": card["dataset_hash"], "by": "episode"}
    summary = {"horizon": horizon, "test_windows": len(rows), "seeds": seeds, "variants": variants,
               "loss_weights": OmegaConf.to_container(cfg.model.loss, resolve=True),
               "interval": f"90 % percentile bootstrap over test windows ({a.bootstrap.resamples} resamples), "
                           "of the mean over seeds",
               "splits": splits, "terrain_ranges": card["terrain_ranges"], "rmse": table,
               "step_h_vs_type3": vs_type3}
    write_text(out_dir / "ablation.json", json.dumps(summary, indent=1))

    metrics: dict[str, Scalar] = {"test_windows": len(rows), "horizon": horizon, "seeds": len(seeds),
                                  "test_episodes": splits["test"]["episodes"]}
    csv_rows = []
    for v, per_comp in table.items():
        suffix = _suffix(v)
        for c, r in per_comp.items():
            for j in range(horizon):
                metrics[f"rmse_{c}_step{j + 1}_{suffix}"] = r["mean"][j]
                if v != "kinematic":
                    metrics[f"rmse_{c}_step{j + 1}_{suffix}_std"] = r["std"][j]
                csv_rows.append({"method": suffix, "component": c, "step": j + 1, "rmse_mean": r["mean"][j],
                                 "rmse_std": r["std"][j], "ci90_low": r["ci90"][j][0], "ci90_high": r["ci90"][j][1]})
    with atomic_path(out_dir / "rmse_per_step.csv") as tmp, tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(csv_rows[0]))
        writer.writeheader()
        writer.writerows(csv_rows)

    # Fig. 4 analogue: three test windows drawn with the seed, each main type's first-seed model
    pick = rows[np.sort(np.random.default_rng(int(cfg.seed)).choice(len(rows), 3, replace=False))]
    samples = {}
    for v in map(str, a.types):
        p, t = rollout(test_data, pick, first_models[v].predict, dt)
        samples[v] = (p, t, test_data.arrays["state"][pick[:, 0]])
    figures = [plot_rmse(table, horizon, out_dir / "rmse_per_step.png"),
               plot_trajectories(samples, out_dir / "trajectories_3x3.png")]
    for f in [*figures, out_dir / "rmse_per_step.csv", out_dir / "ablation.json"]:
        run.log_artifact(f, "ablation")
    return metrics
