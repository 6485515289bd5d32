"""Data generation and the on-disk dataset (paper Sec. V-B).

The episodes that fill it (``stage=datagen``, ``pipeline.stages.datagen``) drive the simulator with
the geometric controller plus temporally correlated perturbations over terrains drawn from the
configured ranges. Each 10 Hz step records M_t (absolute heights), B_t (map-attached, oldest first),
u_t, s_t and s_{t+1}, with episode, terrain and seed ids, and whether its episode is held out for
validation (early stopping and the choice of the loss weights; the loss ablation scores on a test set
of its own episodes, ``stage=ablation``).

File format (``.npz``, schema ``SCHEMA``): the arrays of ``COLUMNS`` plus ``card`` — a JSON string
with the schema version, n_m, d_m, k, the config hash, seeds, samples per terrain, the terrain
geometry the episodes were drawn from and the value ranges.
"""

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.params import STATE_NAMES
from pipeline.results import atomic_path
from pipeline.tracking.content import content_hash

SCHEMA = 2
COLUMNS = {  # name → trailing shape (None: from the card)
    "height_sequence": ("2n_m+1",), "history": ("k", 8), "u": (3,), "state": (5,), "next_state": (5,),
    "episode": (), "step": (), "terrain_id": (), "seed": (), "is_validation": (),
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

    def train_validation(self) -> tuple["Dataset", "Dataset"]:
        held_out = self.arrays["is_validation"].astype(bool)
        return self.subset(~held_out), self.subset(held_out)


def split_by_episode(episode: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Whole episodes go to one side (``is_validation``), so no held-out window shares an episode with
    training."""
    episodes = np.unique(episode)
    n_held = max(1, round(fraction * len(episodes)))
    if n_held >= len(episodes):
        raise InputError(f"data: {len(episodes)} episode(s); a {fraction:.0%} validation split needs more")
    return np.isin(episode, rng.choice(episodes, n_held, replace=False))


@dataclass(frozen=True)
class DataSpec:
    """A dataset as a config names it: the hash of what determines it (data, sim, robot, seed), its store
    entry (``data.store``), the file a stage reads (``data.path`` when set, else the entry), and what its
    card states (M_t's n_m and d_m, the history's k, the control period, the terrains and the geometry they
    were drawn from)."""

    hash: str
    store_path: Path
    path: Path
    seed: int
    n_m: int
    d_m: float
    k: int
    control_dt: float
    terrain_ranges: dict[str, dict[str, list[float]]]  # (low, high) per terrain and dimension (m)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "DataSpec":
        data = cfg["data"]
        digest = content_hash(cfg, ("data", "sim", "robot", "seed"))
        store_path = Path(data["store"]) / f"dataset_s{SCHEMA}_{digest}.npz"
        sim, sensing = cfg["sim"], cfg["sim"]["sensing"]
        return cls(digest, store_path, Path(data["path"]) if data.get("path") else store_path, int(cfg["seed"]),
                   int(sensing["n_m"]), float(sensing["d_m"]), int(sensing["history"]), float(sim["control_dt"]),
                   _terrain_ranges(data["terrains"]))

    def load(self) -> "Dataset":
        """The dataset a stage reads (``stage=datagen`` writes the store entry)."""
        if not self.path.exists():
            raise InputError(f"no dataset at {self.path}: run stage=datagen with this config first, or set data.path")
        return load(self.path)

    def card(self, arrays: dict[str, np.ndarray]) -> dict:
        """The card of a dataset of ``arrays`` generated from this spec."""
        names = list(self.terrain_ranges)
        counts = np.bincount(arrays["terrain_id"], minlength=len(names))
        ranges = {f"{name}": [float(lo), float(hi)] for name, lo, hi in zip(
            STATE_NAMES, arrays["state"].min(0), arrays["state"].max(0), strict=True)}
        ranges |= {f"u_{i}": [float(arrays["u"][:, i].min()), float(arrays["u"][:, i].max())] for i in range(3)}
        return {"schema": SCHEMA, "n_m": self.n_m, "d_m": self.d_m, "k": self.k,
                "control_dt": self.control_dt, "dataset_hash": self.hash, "seed": self.seed,
                "samples": len(arrays["u"]), "episodes": len(np.unique(arrays["episode"])),
                "validation_episodes": sorted(int(e) for e in np.unique(arrays["episode"][arrays["is_validation"]])),
                "samples_per_terrain": {n: int(c) for n, c in zip(names, counts, strict=True)},
                "terrain_ranges": self.terrain_ranges,
                "episode_seeds": sorted({int(s) for s in np.unique(arrays["seed"])}), "ranges": ranges}


def _terrain_ranges(terrains: Mapping[str, Any]) -> dict[str, dict[str, list[float]]]:
    """The geometry the episodes were drawn from, (low, high) per terrain and dimension (m): a drawn range,
    else the fixed value twice. What "inside / outside the training range" is measured against."""
    out = {}
    for name, terrain in terrains.items():
        drawn = terrain.get("randomize") or {}
        out[name] = {key: [float(v) for v in drawn[key]] if key in drawn else [float(terrain[key])] * 2
                     for key in ("height", "riser", "tread") if key in terrain}
    return out


# ---------------------------------------------------------------------------------------------- files
def save(dataset: Dataset, path: Path) -> Path:
    """Written whole or not at all (``atomic_path``)."""
    with atomic_path(Path(path)) as tmp:
        np.savez_compressed(tmp, card=json.dumps(dataset.card, sort_keys=True), **dataset.arrays)
    return Path(path)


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
