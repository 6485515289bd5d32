"""Stage ``datagen``: perturbed geometric-controller episodes → the kinematics dataset (Sec. V-B).

Episodes drive the simulator with the geometric controller plus temporally correlated
perturbations (an Ornstein–Uhlenbeck process per input) over terrains drawn from the configured
ranges, so the data covers the state–input space the MPC visits; the format is
``pipeline.kinematics.dataset``'s.

Writes ``dataset.npz`` and ``dataset_card.json`` to the job directory and the same file into the
dataset store (``data.store/<hash>.npz``), where ``stage=train`` and ``stage=ablation`` find the
dataset their config describes.
"""

import json
import time
from collections import deque
from itertools import islice
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from pipeline.control.geometric import GeometricController
from pipeline.errors import InputError
from pipeline.kinematics import dataset as ds
from pipeline.kinematics.dataset import Dataset
from pipeline.progress import Progress
from pipeline.results import Scalar, write_text
from pipeline.sim.episode import Episode, Observation
from pipeline.sim.loop import drive
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain
from pipeline.stages import spawn_pool
from pipeline.tracking.mlflow import MlflowRun


def _ou(rng: np.random.Generator, n: int, sigma: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """An Ornstein–Uhlenbeck path (n × dims): stationary std ``sigma``, correlation time ``tau``."""
    a = np.exp(-dt / tau)
    out = np.zeros((n, len(sigma)))
    x = rng.normal(0.0, sigma)
    for i in range(n):
        x = a * x + np.sqrt(1 - a * a) * rng.normal(0.0, sigma)
        out[i] = x
    return out


def perturbed_episode(job: tuple[DictConfig, int, str, int]) -> dict[str, np.ndarray]:
    """One perturbed episode on a randomised terrain; returns its per-step records."""
    cfg, episode_id, terrain_name, seed = job
    rng = np.random.default_rng(seed)
    tcfg = cfg.data.terrains[terrain_name]
    d_m = float(cfg.sim.sensing.d_m)
    terrain = build_terrain(TerrainSpec.from_config(tcfg, f"data.terrains.{terrain_name}"), d_m, rng)
    driver = GeometricController.from_config(cfg.data.driver, cfg.robot, d_m)
    pert = cfg.data.perturbation
    dt = float(cfg.sim.control_dt)
    steps = round(float(cfg.data.max_episode_s) / dt)
    noise = _ou(rng, steps, np.array(pert.sigma, float), float(pert.tau_s), dt)
    records: dict[str, list] = {k: [] for k in ds.COLUMNS}
    with Episode.from_config(cfg, terrain, seed) as ep:

        def perturbed(obs: Observation) -> np.ndarray:
            u = np.clip(driver(obs) + noise[len(records["u"])], -ep.u_max, ep.u_max)
            u[0] = max(u[0], float(pert.min_speed))
            return u

        def record(obs: Observation, u: np.ndarray, nxt: Observation) -> None:
            for key, value in (("height_sequence", obs.height_sequence), ("history", obs.history), ("u", u),
                               ("state", obs.state), ("next_state", nxt.state), ("episode", episode_id),
                               ("step", len(records["step"])),
                               ("terrain_id", list(cfg.data.terrains).index(terrain_name)),
                               ("seed", seed), ("is_validation", False)):
                records[key].append(value)

        drive(ep, perturbed, ep.reset(), record, max_steps=steps)
    return {k: np.asarray(v) for k, v in records.items()}


def generate(cfg: DictConfig, progress=None) -> Dataset:
    """Episodes in parallel processes until ``data.samples`` steps are recorded (then truncated)."""
    d = cfg.data
    names = list(d.terrains)
    rng = np.random.default_rng(int(cfg.seed))
    per_episode = float(d.max_episode_s) / float(cfg.sim.control_dt)
    # a generous cap: episodes that reach their goal early are short; the loop stops once enough are in
    n_jobs = 4 * int(np.ceil(int(d.samples) / per_episode)) + 2 * int(d.workers)
    jobs = [(cfg, i, names[i % len(names)], int(rng.integers(2**31 - 1))) for i in range(n_jobs)]
    parts: list[dict[str, np.ndarray]] = []
    total = 0
    # Jobs go out a few at a time and every one sent is waited for: a pool terminated with tasks still in its
    # pipe can hang for ever (its task thread blocked writing to workers that are gone).
    queued, pending = iter(jobs), deque()
    with spawn_pool(int(d.workers)) as pool:
        pending.extend(pool.apply_async(perturbed_episode, (job,)) for job in islice(queued, 2 * int(d.workers)))
        while pending and total < int(d.samples):
            part = pending.popleft().get()  # in job order: the result does not depend on timing
            if len(part["u"]):
                parts.append(part)
                total += len(part["u"])
            if progress is not None:
                progress(len(part["u"]))
            if total < int(d.samples) and (job := next(queued, None)) is not None:
                pending.append(pool.apply_async(perturbed_episode, (job,)))
        for extra in pending:
            extra.wait()
        pool.close()
        pool.join()
    if total < int(d.samples):
        raise InputError(f"data.samples={d.samples}: only {total} steps from {n_jobs} episodes; "
                         "raise data.max_episode_s")
    arrays = {k: np.concatenate([p[k] for p in parts])[: int(d.samples)] for k in ds.COLUMNS}
    arrays["is_validation"] = ds.split_by_episode(arrays["episode"], float(d.validation_fraction), rng)
    return Dataset(arrays, ds.DataSpec.from_config(cfg).card(arrays))


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    t0 = time.perf_counter()
    with Progress(int(cfg.data.samples), "datagen", "sample") as bar:
        data = generate(cfg, progress=bar.update)
        bar.close(f"{data.card['episodes']} episodes")
    wall = time.perf_counter() - t0
    path = ds.save(data, out_dir / "dataset.npz")
    write_text(out_dir / "dataset_card.json", json.dumps(data.card, indent=2, sort_keys=True) + "\n")
    store = ds.DataSpec.from_config(cfg).store_path
    store.parent.mkdir(parents=True, exist_ok=True)
    ds.save(data, store)
    run.log_artifact(out_dir / "dataset_card.json")
    run.log_artifact(path, "dataset")
    run.set_tags({"dataset.hash": data.card["dataset_hash"], "dataset.store": str(store)})
    card = data.card
    return {"samples": card["samples"], "episodes": card["episodes"],
            "validation_episodes": len(card["validation_episodes"]),
            "validation_samples": int(data.arrays["is_validation"].sum()), "dataset_hash": card["dataset_hash"],
            **{f"samples_{k}": v for k, v in card["samples_per_terrain"].items()},
            "wall_generation_s": wall, "wall_samples_per_s": card["samples"] / wall}
