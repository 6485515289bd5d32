"""Stability, Swing and Shock (eq. 20) and the aggregate penalty, with two normalisations.

Each run gives six raw indicators (``indicators.raw_indicators``); runs are averaged over repeats
per (terrain, method) — the paper reports means across repetitions — then each indicator is
normalised and paired:
  Stability = ½(norm|φ|max + norm|θ_p|max), Swing = ½(norm|φ̇|max + norm|θ̇_p|max),
  Shock = ½(norm|a_x|max + norm|a_z|max); aggregate = mean of the three (lower is better).

``paper``: min–max within a terrain over the paper's three methods (adaptive, fixed NMPC, PPO: the
paper's reading); every other row (baselines, attribution) has no paper reading. A tie (every method
equal, or a single method) normalises to 0: no method is worse than another. These numbers change
when a method is added or removed, which is why only the paper's three enter them.
``physical``: each indicator divided by a fixed reference scale from config (``compare.scales``),
independent of which methods are compared.
"""

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the tables need pandas; one episode's penalty (``run_penalty``) does not
    import pandas as pd

PAIRS: dict[str, tuple[str, str]] = {
    "stability": ("max_abs_roll", "max_abs_pitch"),
    "swing": ("max_abs_roll_rate", "max_abs_pitch_rate"),
    "shock": ("max_abs_ax", "max_abs_az"),
}
INDICATORS = [name for pair in PAIRS.values() for name in pair]
TERMS = [*PAIRS, "aggregate"]


def _minmax(values: "pd.Series") -> "pd.Series":
    span = values.max() - values.min()
    return (values - values.min()) / span if span > 0 else values * 0.0


def penalties(runs: "pd.DataFrame", scales: dict[str, float],
              paper_methods: list[str] | None = None) -> "pd.DataFrame":
    """One row per (terrain, method): mean raw indicators, success rate, and every penalty term under
    both normalisations (columns ``<term>_paper``, ``<term>_physical``). ``paper_methods``: the methods
    the paper normalisation ranges over (None: every method); the others' paper columns are NaN."""
    import pandas as pd

    missing = {"terrain", "method", *INDICATORS} - set(runs.columns)
    if missing:
        raise ValueError(f"runs lack {sorted(missing)}")
    agg = {**{k: "mean" for k in INDICATORS}, "success": "mean", "repeat": "count"}
    if "time_to_goal_s" in runs:
        agg["time_to_goal_s"] = "mean"
    table = runs.groupby(["terrain", "method"], sort=False).agg(agg).rename(columns={"repeat": "repeats",
                                                                                     "success": "success_rate"})
    methods = table.index.get_level_values("method")
    among = methods.isin(paper_methods) if paper_methods is not None else np.ones(len(table), bool)
    paper = (table[INDICATORS].where(pd.Series(among, index=table.index), axis=0)
             .groupby(level="terrain", group_keys=False).transform(_minmax))
    normed = {"paper": paper, "physical": table[INDICATORS] / pd.Series({k: float(scales[k]) for k in INDICATORS})}
    for reading, norm in normed.items():
        for term, (a, b) in PAIRS.items():
            table[f"{term}_{reading}"] = (norm[a] + norm[b]) / 2
        table[f"aggregate_{reading}"] = table[[f"{t}_{reading}" for t in PAIRS]].mean(axis=1)
    return table.reset_index()


def physical_terms(indicators: dict, scales: dict[str, float]) -> dict[str, float]:
    """One run's (or segment's) ``<term>_physical`` for Stability, Swing, Shock and the aggregate."""
    terms = {f"{t}_physical": (indicators[a] / scales[a] + indicators[b] / scales[b]) / 2
             for t, (a, b) in PAIRS.items()}
    return {**terms, "aggregate_physical": float(np.mean(list(terms.values())))}


def run_penalty(indicators: dict, scales: dict[str, float]) -> float:
    """One run's aggregate penalty in the physical normalisation (what a λ sweep minimises)."""
    return physical_terms(indicators, scales)["aggregate_physical"]


def aggregate(table: "pd.DataFrame", reading: str) -> dict[str, float]:
    """Mean aggregate penalty per method over terrains (the methods that have this reading)."""
    means = table.groupby("method", sort=False)[f"aggregate_{reading}"].mean(numeric_only=True)
    return {m: float(v) for m, v in means.items() if np.isfinite(v)}


def improvements(means: dict[str, float]) -> dict[str, dict[str, float]]:
    """improvements[a][b] = how much lower a's penalty is than b's, in % of b's (NaN when b's is 0)."""
    return {a: {b: float(100 * (pb - pa) / pb) if pb > 0 else float("nan") for b, pb in means.items() if b != a}
            for a, pa in means.items()}


def finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None
