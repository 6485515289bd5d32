"""Where the fixed NMPC loses to the geometric controller whose flipper targets it tracks (#31): the
paired gap, geometric minus NMPC, per indicator term over whole episodes, per phase of the course, and
in tracking those targets. Negative: the geometric controller's penalty (or error) is the smaller.

Phases, by the COM x against the course's feature (its first and last height change) and the robot's
half length ℓ: *approach* while the front (x + ℓ) is short of the first edge, *feature* (the climb or
descent) until the COM has passed the last edge, *level-off* after (the rear half coming over it, to
the goal). A phase's indicators are
the maxima of the signals inside it (``indicators.npz``), its penalty the physical aggregate of those.
Each job's phase maxima and tracking errors are columns of ``runs`` (``stages.compare`` adds them:
they need the course and the flipper rules, which live above this layer). ``configuration_gaps`` ranks
the swept configurations of a tuning multirun by the same gap (#31: levers chosen on tuning seeds).
"""

import numpy as np
import pandas as pd

from pipeline.metrics.indicators import LABELS
from pipeline.metrics.penalties import TERMS, finite_or_none, physical_terms
from pipeline.metrics.statistics import mean_with_interval, resample_indices

PHASES = ("approach", "feature", "level_off")
TRACKING = ("tracking_front_rms", "tracking_rear_rms")  # flipper angle − the rules' target (rad), control steps


def phase_masks(x: np.ndarray, span: tuple[float, float], half_length: float) -> dict[str, np.ndarray]:
    """Which samples (COM x) lie in each phase of a course whose feature spans ``span``."""
    approach = x + half_length < span[0]
    level_off = x > span[1]
    return {"approach": approach, "feature": ~approach & ~level_off, "level_off": level_off}


def phase_maxima(signals: dict[str, np.ndarray], span: tuple[float, float], half_length: float) -> dict[str, float]:
    """``<phase>.<indicator>``: each indicator's maximum inside each phase (NaN where the robot never got there)."""
    out = {}
    for phase, inside in phase_masks(signals["x"], span, half_length).items():
        for name in LABELS:
            out[f"{phase}.{name}"] = float(signals[name][inside].max()) if inside.any() else float("nan")
    return out


def _gap(sub: pd.DataFrame, column: str, resamples: int, seed: int) -> dict:
    """Mean and 90 % paired-bootstrap interval of reference − method over the repeats both finished
    (``sub``: one row per repeat, ``<column>_ref`` and ``<column>_ours``), with both means."""
    ref, ours = sub[f"{column}_ref"].to_numpy(float), sub[f"{column}_ours"].to_numpy(float)
    ok = np.isfinite(ref) & np.isfinite(ours)
    if not ok.any():
        return {"mean": None, "ci90": None, "pairs": 0, "reference": None, "method": None}
    diff = ref[ok] - ours[ok]
    summary = mean_with_interval(diff, resample_indices(np.zeros(len(diff)), resamples, seed))
    return {"mean": summary["mean"], "ci90": summary["ci90"], "pairs": summary["n"],
            "reference": float(ref[ok].mean()), "method": float(ours[ok].mean())}


def gap_cell(stat: dict) -> str:
    """A gap (``_gap``'s mean and interval) as a table cell: "+0.012 [-0.004, +0.027]", "–" without pairs."""
    return "–" if stat["mean"] is None else f"{stat['mean']:+.3f} [{stat['ci90'][0]:+.3f}, {stat['ci90'][1]:+.3f}]"


def reference_gap(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
                  reference: str = "geometric", method: str = "nmpc_fixed") -> dict:
    """Per terrain and over all (repeats resampled as pairs): the gap ``reference`` − ``method`` in each
    physical term (whole episode), in each phase's physical aggregate, and in each flipper's tracking RMS."""
    rows = []
    for record in runs[runs.method.isin([reference, method])].to_dict("records"):
        row = {"terrain": record["terrain"], "repeat": record["repeat"], "method": record["method"],
               **physical_terms(record, scales), **{k: record.get(k, np.nan) for k in TRACKING}}
        for phase in PHASES:
            maxima = {name: record.get(f"{phase}.{name}", np.nan) for name in LABELS}
            row[f"{phase}_physical"] = physical_terms(maxima, scales)["aggregate_physical"]
        rows.append(row)
    table = pd.DataFrame(rows)
    columns = [f"{t}_physical" for t in TERMS] + [f"{p}_physical" for p in PHASES] + list(TRACKING)
    if table.empty:
        return {}
    ours = table[table.method == method].set_index(["terrain", "repeat"])[columns]
    ref = table[table.method == reference].set_index(["terrain", "repeat"])[columns]
    pairs = ref.add_suffix("_ref").join(ours.add_suffix("_ours"), how="inner").reset_index()
    by_terrain = {terrain: {c: _gap(sub, c, resamples, seed) for c in columns}
                  for terrain, sub in [*pairs.groupby("terrain", sort=False), ("all", pairs)]}
    return {"reference": reference, "method": method, "phases": list(PHASES), "by_terrain": by_terrain}


def configuration_gaps(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
                       reference: str = "geometric") -> list[dict]:
    """Each configuration of ``runs`` (its ``configuration`` column: the swept overrides besides terrain
    and repeat; the ``reference`` rows have none) against ``reference`` on the same seeds: the aggregate
    gap, overall and per terrain, the term gaps, success rates and mean time to goal of both; best
    (highest aggregate gap) first. A configuration that finishes fewer episodes than the reference is
    marked: a timed-out episode stops early and its maxima stay small."""
    ref = runs[runs.method == reference]
    out = []
    for name, sub in runs[runs.method != reference].groupby("configuration", sort=False):
        gap = reference_gap(pd.concat([ref, sub.assign(method="tuned")]), scales, resamples, seed, reference, "tuned")
        everywhere = gap["by_terrain"]["all"]
        success = {label: float(part["success"].mean()) for label, part in (("method", sub), ("reference", ref))}
        out.append({"configuration": name, "aggregate": everywhere["aggregate_physical"],
                    "terms": {t: everywhere[f"{t}_physical"] for t in ("stability", "swing", "shock")},
                    "by_terrain": {t: g["aggregate_physical"] for t, g in gap["by_terrain"].items() if t != "all"},
                    "success_rate": success, "fewer_successes": success["method"] < success["reference"],
                    "time_to_goal_s": {label: finite_or_none(part["time_to_goal_s"].mean())  # successes only
                                       for label, part in (("method", sub), ("reference", ref))}})
    return sorted(out, key=lambda r: -np.inf if r["aggregate"]["mean"] is None else r["aggregate"]["mean"],
                  reverse=True)

