"""Data generation and the on-disk dataset (paper Sec. V-B).

Episodes drive the simulator with the geometric controller plus temporally correlated
perturbations (an Ornstein–Uhlenbeck process per input) over terrains drawn from the configured
ranges, so the data covers the state–input space the MPC visits. Each 10 Hz step records
M_t (absolute heights), B_t (map-attached, oldest first), u_t, s_t and s_{t+1}, with episode,
terrain and seed ids.

File format (``.npz``, schema ``SCHEMA``): the arrays of ``COLUMNS`` plus ``card`` — a JSON string
with the schema version, n_m, d_m, k, the config hash, seeds, samples per terrain and value ranges.
"""

import hashlib
import json
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from pipeline.control.geometric import GeometricController
from pipeline.errors import InputError
from pipeline.sim.episode import Episode
from pipeline.sim.terrain import build_terrain

SCHEMA = 1
STATE_NAMES = ("x", "z", "pitch", "front_flipper", "rear_flipper")
COLUMNS = {  # name → trailing shape (None: from the card)
    "height_sequence": ("2n_m+1",), "history": ("k", 8), "u": (3,), "state": (5,), "next_state": (5,),
    "episode": (), "step": (), "terrain_id": (), "seed": (), "is_test": (),
}


@dataclass
class Dataset:
    arrays: dict[str, np.ndarray]
    card: dict

    @property
    def n(self) -> int:
        return len(self.arrays["u"])

    def subset(self, mask: np.ndarray) -> "Dataset":
        return Dataset({k: v[mask] for k, v in self.arrays.items()}, self.card)

    def train_test(self) -> tuple["Dataset", "Dataset"]:
        test = self.arrays["is_test"].astype(bool)
        return self.subset(~test), self.subset(test)


def split_by_episode(episode: np.ndarray, test_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Whole episodes go to one side (``is_test``), so no test window shares an episode with training."""
    episodes = np.unique(episode)
    n_test = max(1, round(test_fraction * len(episodes)))
    if n_test >= len(episodes):
        raise InputError(f"data: {len(episodes)} episode(s); a {test_fraction:.0%} test split needs more")
    return np.isin(episode, rng.choice(episodes, n_test, replace=False))


def dataset_hash(cfg: DictConfig) -> str:
    """What determines the data: the data (terrains, driver, perturbation), sim, robot config and the seed."""
    keys = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("data", "sim", "robot")}
    keys["seed"] = int(cfg.seed)
    text = json.dumps(keys, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def store_path(cfg: DictConfig) -> Path:
    """Where the dataset this config describes lives in the store (``data.store``)."""
    return Path(cfg.data.store) / f"dataset_s{SCHEMA}_{dataset_hash(cfg)}.npz"


def for_config(cfg: DictConfig) -> Dataset:
    """``data.path`` when set, else the store entry of this config (``stage=datagen`` writes it)."""
    path = Path(cfg.data.path) if cfg.data.get("path") else store_path(cfg)
    if not path.exists():
        raise InputError(f"no dataset at {path}: run stage=datagen with this config first, or set data.path")
    return load(path)


# ------------------------------------------------------------------------------------------ generation
def _ou(rng: np.random.Generator, n: int, sigma: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """An Ornstein–Uhlenbeck path (n × dims): stationary std ``sigma``, correlation time ``tau``."""
    a = np.exp(-dt / tau)
    out = np.zeros((n, len(sigma)))
    x = rng.normal(0.0, sigma)
    for i in range(n):
        x = a * x + np.sqrt(1 - a * a) * rng.normal(0.0, sigma)
        out[i] = x
    return out


def run_episode(job: tuple[DictConfig, int, str, int]) -> dict[str, np.ndarray]:
    """One perturbed episode on a randomised terrain; returns its per-step records."""
    cfg, episode_id, terrain_name, seed = job
    rng = np.random.default_rng(seed)
    tcfg = cfg.data.terrains[terrain_name]
    d_m = float(cfg.sim.sensing.d_m)
    terrain = build_terrain(tcfg, d_m, rng)
    driver = GeometricController.from_config(cfg.data.driver, cfg.robot, d_m)
    pert = cfg.data.perturbation
    dt = float(cfg.sim.control_dt)
    steps = round(float(cfg.data.max_episode_s) / dt)
    noise = _ou(rng, steps, np.array(pert.sigma, float), float(pert.tau_s), dt)
    records: dict[str, list] = {k: [] for k in COLUMNS}
    with Episode(cfg.sim, cfg.robot, terrain, seed) as ep:
        obs = ep.reset()
        for i in range(steps):
            if ep.done:
                break
            u = np.clip(driver(obs) + noise[i], -ep.u_max, ep.u_max)
            u[0] = max(u[0], float(pert.min_speed))
            nxt = ep.step(u)
            for key, value in (("height_sequence", obs.height_sequence), ("history", obs.history), ("u", u),
                               ("state", obs.state), ("next_state", nxt.state), ("episode", episode_id),
                               ("step", i), ("terrain_id", list(cfg.data.terrains).index(terrain_name)),
                               ("seed", seed), ("is_test", False)):
                records[key].append(value)
            obs = nxt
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
    ctx = mp.get_context("spawn")
    total = 0
    with ctx.Pool(int(d.workers)) as pool:
        for part in pool.imap(run_episode, jobs):  # ordered: the result does not depend on timing
            if len(part["u"]):
                parts.append(part)
                total += len(part["u"])
            if progress is not None:
                progress(len(part["u"]))
            if total >= int(d.samples):
                pool.terminate()
                break
    if total < int(d.samples):
        raise InputError(f"data.samples={d.samples}: only {total} steps from {n_jobs} episodes; "
                         "raise data.max_episode_s")
    arrays = {k: np.concatenate([p[k] for p in parts])[: int(d.samples)] for k in COLUMNS}
    arrays["is_test"] = split_by_episode(arrays["episode"], float(d.test_fraction), rng)
    return Dataset(arrays, make_card(cfg, arrays))


def make_card(cfg: DictConfig, arrays: dict[str, np.ndarray]) -> dict:
    names = list(cfg.data.terrains)
    counts = np.bincount(arrays["terrain_id"], minlength=len(names))
    ranges = {f"{name}": [float(lo), float(hi)] for name, lo, hi in zip(
        STATE_NAMES, arrays["state"].min(0), arrays["state"].max(0), strict=True)}
    ranges |= {f"u_{i}": [float(arrays["u"][:, i].min()), float(arrays["u"][:, i].max())] for i in range(3)}
    return {"schema": SCHEMA, "n_m": int(cfg.sim.sensing.n_m), "d_m": float(cfg.sim.sensing.d_m),
            "k": int(cfg.sim.sensing.history), "control_dt": float(cfg.sim.control_dt),
            "dataset_hash": dataset_hash(cfg), "seed": int(cfg.seed), "samples": len(arrays["u"]),
            "episodes": len(np.unique(arrays["episode"])),
            "test_episodes": sorted(int(e) for e in np.unique(arrays["episode"][arrays["is_test"]])),
            "samples_per_terrain": {n: int(c) for n, c in zip(names, counts, strict=True)},
            "episode_seeds": sorted({int(s) for s in np.unique(arrays["seed"])}), "ranges": ranges}


# ---------------------------------------------------------------------------------------------- files
def save(dataset: Dataset, path: Path) -> Path:
    np.savez_compressed(path, card=json.dumps(dataset.card, sort_keys=True), **dataset.arrays)
    return path


def load(path: Path) -> Dataset:
    """Read and validate; every problem names the file and the field."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"dataset {path} does not exist")
    try:
        z = np.load(path, allow_pickle=False)
        card = json.loads(str(z["card"]))
    except Exception as exc:
        raise InputError(f"dataset {path}: not a readable dataset file ({type(exc).__name__}: {exc})") from exc
    if card.get("schema") != SCHEMA:
        raise InputError(f"dataset {path}: schema {card.get('schema')!r}, this code reads schema {SCHEMA}")
    missing = [c for c in COLUMNS if c not in z.files]
    if missing:
        raise InputError(f"dataset {path}: missing column(s) {missing}")
    arrays = {c: z[c] for c in COLUMNS}
    n = len(arrays["u"])
    dims = {"2n_m+1": 2 * card["n_m"] + 1, "k": card["k"]}
    for col, shape in COLUMNS.items():
        want = (n, *(dims.get(s, s) for s in shape))
        if arrays[col].shape != want:
            raise InputError(f"dataset {path}: column '{col}' has shape {arrays[col].shape}, expected {want}")
        if arrays[col].dtype.kind == "f" and not np.isfinite(arrays[col]).all():
            bad = int((~np.isfinite(arrays[col])).reshape(n, -1).any(1).sum())
            raise InputError(f"dataset {path}: column '{col}' has NaN/inf in {bad} row(s)")
    return Dataset(arrays, card)
