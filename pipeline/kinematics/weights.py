"""``weights.npz`` (the format ``pipeline.kinematics.model.export`` writes) without torch: where the model
store keeps this config's f_θ, and reading it, which is what the NMPC's model backends need."""

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError, first_line
from pipeline.tracking.content import content_hash


def read_weights(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of a ``weights.npz``, checked: readable, every array of the format with its shape,
    all finite, the input scales positive. Any problem is one ``InputError`` naming the file and what is wrong."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"model.weights: {path} does not exist (run stage=train first)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
        n_in, hidden, blocks = int(meta["n_in"]), int(meta["hidden"]), int(meta["blocks"])
    except Exception as exc:
        raise InputError(f"{path}: not a readable weights file ({type(exc).__name__}: {first_line(exc, 120)})") \
            from None
    expected = {"in_mean": (n_in,), "in_std": (n_in,), "out_mean": (5,), "out_std": (5,), "W0": (hidden, n_in),
                "b0": (hidden,), "W_head": (5, hidden), "b_head": (5,),
                **{f"W{i}": (hidden, hidden) for i in range(1, blocks + 1)},
                **{f"b{i}": (hidden,) for i in range(1, blocks + 1)}}
    for name, shape in expected.items():
        if name not in arrays:
            raise InputError(f"{path}: no array '{name}' (a weights file holds {', '.join(expected)} and meta)")
        if arrays[name].shape != shape:
            raise InputError(f"{path}: '{name}' has shape {arrays[name].shape}, expected {shape} (meta: n_in={n_in}, "
                             f"hidden={hidden}, blocks={blocks})")
        if not np.isfinite(arrays[name]).all():
            raise InputError(f"{path}: '{name}' holds NaN or inf")
    if not (arrays["in_std"] > 0).all():  # the divisor of z = (x − μ)/σ: a zero makes the generated C all inf
        raise InputError(f"{path}: 'in_std' holds {int((arrays['in_std'] <= 0).sum())} value(s) ≤ 0 (an input scale "
                         "must be positive)")
    return arrays, meta


@dataclass(frozen=True)
class ModelStore:
    """Where ``stage=train`` puts the f_θ a config describes (``model.store/<hash>``, the hash of what
    determines a trained model: the model config, the dataset it was trained on, the seed), and the weights
    the controllers use (``model.weights`` when set, else that entry's ``weights.npz``). The servo limits
    (``model.flipper_limits``, the robot's, hashed there) and, for the paper's ``flippers: learned``, the
    mode itself are left out, so a learned model keeps the hash it had before the hybrid modes existed."""

    hash: str
    directory: Path
    weights: Path

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "ModelStore":
        model = cfg["model"]
        paper = model.get("flippers", "learned") == "learned"
        exclude = ("model.weights", "model.flipper_limits", *(("model.flippers",) if paper else ()))
        digest = content_hash(cfg, ("model", "data", "sim", "robot", "seed"), exclude=exclude)
        directory = Path(model["store"]) / digest
        return cls(digest, directory, Path(model["weights"]) if model.get("weights") else directory / "weights.npz")


def check_compatible(meta: dict, card: dict, where: str) -> None:
    """A model trained for another n_m or k cannot read this data: say which field differs."""
    for field in ("n_m", "k"):
        if meta[field] != card[field]:
            raise InputError(f"{where}: model {field}={meta[field]} but the dataset has {field}={card[field]}")
