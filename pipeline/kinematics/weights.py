"""Reading ``weights.npz`` (the format ``pipeline.kinematics.model.export`` writes) without torch: what
the NMPC's model backends load."""

import json
from pathlib import Path

import numpy as np

from pipeline.errors import InputError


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
        first = next((line for line in str(exc).splitlines() if line.strip()), "")
        raise InputError(f"{path}: not a readable weights file ({type(exc).__name__}: {first[:120]})") from None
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
