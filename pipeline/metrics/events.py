"""The event-aligned view of the comparison: the indicators within ±``window_s`` of each instruction of
the adaptive controller, against the fixed NMPC's over the same stretch of terrain (the x the adaptive
robot covered in that window) on the same seed. It isolates what an edit does where it is made, which
the whole-episode maxima blur. Reads each job's ``adaptation.jsonl`` and ``indicators.npz``."""

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.metrics.indicators import LABELS
from pipeline.metrics.penalties import physical_terms
from pipeline.metrics.statistics import improvement_pct, resample_indices
from pipeline.results import INDICATORS_FILE, read_updates


def _maxima(signals: dict, inside: np.ndarray) -> dict[str, float]:
    return {k: float(signals[k][inside].max()) for k in LABELS}


def event_rows(runs: pd.DataFrame, scales: dict[str, float], window_s: float, method: str = "nmpc_adaptive",
               reference: str = "nmpc_fixed") -> pd.DataFrame:
    """One row per instruction after t = 0 of ``method``'s episodes: its class, t, x and the physical
    aggregate of both methods' indicators over the window (``reference`` at the same x, same repeat)."""
    ref = {(r.terrain, r.repeat): r.job_dir for r in runs[runs.method == reference].itertuples()}
    rows = []
    for r in runs[runs.method == method].itertuples():
        if (r.terrain, r.repeat) not in ref:
            continue
        ours = dict(np.load(Path(r.job_dir) / INDICATORS_FILE))
        theirs = dict(np.load(Path(ref[r.terrain, r.repeat]) / INDICATORS_FILE))
        for update in read_updates(Path(r.job_dir)):
            if update.t <= 0:
                continue  # the first instruction, before the robot moves
            inside = np.abs(ours["t"] - update.t) <= window_s
            if not inside.any():
                continue
            lo, hi = ours["x"][inside].min(), ours["x"][inside].max()
            there = (theirs["x"] >= lo) & (theirs["x"] <= hi)
            if not there.any():
                continue
            rows.append({"terrain": r.terrain, "repeat": r.repeat, "class": update.terrain["class"],
                         "t": update.t, "x_from": float(lo), "x_to": float(hi),
                         "ours": physical_terms(_maxima(ours, inside), scales)["aggregate_physical"],
                         "theirs": physical_terms(_maxima(theirs, there), scales)["aggregate_physical"]})
    return pd.DataFrame(rows)


def event_summary(events: pd.DataFrame, resamples: int, seed: int) -> dict:
    """Per (terrain, class): the number of instructions, both means and the improvement with its 90 %
    paired-bootstrap interval over the instructions."""
    out: dict = {}
    for (terrain, cls), g in events.groupby(["terrain", "class"], sort=False):
        idx = resample_indices(np.zeros(len(g)), resamples, seed)
        out.setdefault(terrain, {})[cls] = {"instructions": len(g), "adaptive": float(g.ours.mean()),
                                            "fixed": float(g.theirs.mean()),
                                            "improvement_physical_pct": improvement_pct(g.ours.to_numpy(),
                                                                                        g.theirs.to_numpy(), idx)}
    return out
