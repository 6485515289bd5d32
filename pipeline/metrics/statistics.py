"""Paired-bootstrap intervals (the comparison, the sensitivity probes, the event-aligned view, the loss
ablation's test windows, the NMPC bench's episodes).

Episodes of two methods on the same seed are a pair. Resampling pairs — within each stratum (a
terrain), as many as it holds — keeps the pairing, so an interval is that of the difference between
methods, not of two noisy means; every method of a table is read on the same resamples.
"""

import numpy as np

LEVEL = 0.90  # the intervals' coverage: 90 %, two-sided percentile


def resample_indices(strata: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """(resamples, n) indices into the n pairs: each row draws, within every stratum, as many pairs as
    the stratum holds, with replacement."""
    strata = np.asarray(strata)
    rng = np.random.default_rng(seed)
    idx = np.empty((resamples, len(strata)), dtype=np.int64)
    for stratum in dict.fromkeys(strata.tolist()):
        members = np.flatnonzero(strata == stratum)
        idx[:, members] = rng.choice(members, (resamples, len(members)))
    return idx


def bounds(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``LEVEL`` percentile interval over the resamples (axis 0), elementwise for the axes behind it."""
    tail = round(50 * (1 - LEVEL), 9)  # 5 %, exactly: 100 (1 − 0.9) / 2 is 4.999… in floating point
    lo, hi = np.percentile(samples, [tail, 100 - tail], axis=0)
    return lo, hi


def interval(samples: np.ndarray) -> list[float]:
    lo, hi = bounds(np.asarray(samples).ravel())
    return [float(lo), float(hi)]


def mean_with_interval(values: np.ndarray, idx: np.ndarray) -> dict[str, object]:
    """{mean, ci90, n} of per-pair values over the resamples ``idx``."""
    values = np.asarray(values, float)
    return {"mean": float(values.mean()), "ci90": interval(values[idx].mean(1)), "n": len(values)}


def improvement_pct(ours: np.ndarray, theirs: np.ndarray, idx: np.ndarray) -> dict[str, object]:
    """How much lower ``ours`` is than ``theirs`` over the pairs, in % of theirs (positive: ours is
    better for a penalty): 100 (Σ theirs − Σ ours) / Σ theirs, with its interval over ``idx``."""
    ours, theirs = np.asarray(ours, float), np.asarray(theirs, float)
    boot = 100 * (theirs[idx].sum(1) - ours[idx].sum(1)) / theirs[idx].sum(1)
    return {"mean": float(100 * (theirs.sum() - ours.sum()) / theirs.sum()), "ci90": interval(boot),
            "n_pairs": len(ours)}


def verdict(claim: float, ci: list[float]) -> str:
    """Where a published number lies against a measured interval: inside, below or above it."""
    return "inside" if ci[0] <= claim <= ci[1] else ("below" if claim < ci[0] else "above")
