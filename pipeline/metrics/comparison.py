"""The Table II analogue from a controller multirun: penalties per terrain and method, the aggregate
and the improvements, as CSV, Markdown, JSON and figures (grouped bars with intervals, raw indicators).

Methods are compared on paired seeds: repeat r of every method on a terrain shares its episode seed.
Each (terrain, method) cell carries 90 % paired-bootstrap intervals of its mean indicators and
physical terms, and ``statistics`` the percent improvement of the physical aggregate between methods
with its interval (``metrics.statistics``); the paper normalisation, a min–max on means, has none."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.metrics.breakdown import configuration_gaps, gap_cell, reference_gap
from pipeline.metrics.events import event_rows, event_summary
from pipeline.metrics.indicators import LABELS
from pipeline.metrics.penalties import (
    INDICATORS,
    PAIRS,
    TERMS,
    aggregate,
    finite_or_none,
    improvements,
    penalties,
    physical_terms,
)
from pipeline.metrics.statistics import improvement_pct, mean_with_interval, resample_indices
from pipeline.results import atomic_path, sweep_rows, write_text

READINGS = ("paper", "physical")


def runs_of(sweep_dir: Path) -> pd.DataFrame:
    """One row per finished control episode of the sweep: terrain, method, seed, indicators, success."""
    rows = [r for r in sweep_rows(sweep_dir) if {"controller", "terrain", *INDICATORS} <= set(r)]
    if not rows:
        raise InputError(f"{sweep_dir}: no finished stage=control jobs (metrics.json with controller, terrain and "
                         "the raw indicators)")
    runs = pd.DataFrame(rows).rename(columns={"controller": "method"})
    runs["success"] = runs["success"].astype(float)
    runs["job_dir"] = [str(Path(sweep_dir) / str(job)) for job in runs["job"]]
    return runs


def degraded(runs: pd.DataFrame) -> pd.Series:
    """The episodes whose regulator failed at least once (a 401, a server down: λ_{t−1} kept): not the
    method they are labelled with, so the comparison leaves them out and names them."""
    errors = runs["adapt_errors"] if "adapt_errors" in runs else pd.Series(0, index=runs.index)
    return pd.to_numeric(errors, errors="coerce").fillna(0) > 0


PHYSICAL = [f"{t}_physical" for t in TERMS]


def paired_runs(runs: pd.DataFrame, scales: dict[str, float]) -> pd.DataFrame:
    """The runs of the repeats every method of a terrain finished, sorted by (terrain, repeat, method), with
    each run's physical terms: the pairs the intervals resample."""
    runs = runs.assign(**pd.DataFrame([physical_terms(r, scales) for r in runs.to_dict("records")],
                                      index=runs.index))
    methods = runs.groupby("terrain", sort=False)["method"].nunique()
    complete = runs.groupby(["terrain", "repeat"])["method"].transform("nunique") == runs.terrain.map(methods)
    return runs[complete].sort_values(["terrain", "repeat", "method"], kind="stable")


def statistics(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
               ours: str | tuple[str, ...] = "nmpc_adaptive", reference: str = "nmpc_fixed") -> tuple[dict, dict]:
    """(intervals per terrain, method and column; the ``statistics`` block): 90 % paired-bootstrap
    intervals over the pairs (terrain, repeat), terrains as strata, the same resamples for every method;
    improvements of every method over ``reference`` and of ``ours`` (one method or several) over every other."""
    pairs = paired_runs(runs, scales)
    first = pairs.method.iloc[0] if len(pairs) else None
    keys = pairs[pairs.method == first][["terrain", "repeat"]]
    idx = resample_indices(keys.terrain.to_numpy(), resamples, seed)
    column = {m: g.set_index(["terrain", "repeat"]).loc[list(keys.itertuples(index=False, name=None))]
              for m, g in pairs.groupby("method", sort=False)}
    cells: dict = {}
    for terrain in dict.fromkeys(keys.terrain):
        inside = np.flatnonzero(keys.terrain.to_numpy() == terrain)
        local = np.searchsorted(inside, idx[:, inside])  # the terrain's own draws, as indices into it
        for m, runs_m in column.items():
            sub = runs_m.iloc[inside]
            cells.setdefault(terrain, {})[m] = {c: mean_with_interval(sub[c].to_numpy(), local)["ci90"]
                                                for c in [*INDICATORS, *PHYSICAL]}
    agg = {m: r["aggregate_physical"].to_numpy() for m, r in column.items()}
    wanted = [(m, reference) for m in agg if m != reference] + \
             [(o, m) for o in ((ours,) if isinstance(ours, str) else ours) for m in agg if m not in (o, reference)]
    block = {"repeats_per_cell": int(keys.groupby("terrain").size().min()) if len(keys) else 0,
             "pairs": "episodes of each method on the same seed (terrain, repeat), every method finished",
             "interval": f"90 % percentile bootstrap over pairs, terrains as strata ({resamples} resamples)",
             "aggregate_physical": {m: mean_with_interval(v, idx) for m, v in agg.items()},
             "improvement_physical_pct": {f"{a}_vs_{b}": improvement_pct(agg[a], agg[b], idx)
                                          for a, b in wanted if a in agg and b in agg}}
    return cells, block


def markdown(table: pd.DataFrame, reading: str, cells: dict) -> str:
    lines = ["| Terrain | Method | Stability | Swing | Shock | Aggregate | success | repeats |", "|---" * 8 + "|"]
    for _, r in table.iterrows():
        if not np.isfinite(r[f"aggregate_{reading}"]):
            continue  # no paper reading outside the paper's three methods
        ci = cells.get(r.terrain, {}).get(r.method, {})
        values = [f"{r[f'{t}_{reading}']:.3g}" + (" [{:.3g}, {:.3g}]".format(*ci[f"{t}_{reading}"])
                                                  if f"{t}_{reading}" in ci else "") for t in TERMS]
        lines.append(f"| {r.terrain} | {r.method} | {' | '.join(values)} | {r.success_rate:.2f} | {r.repeats} |")
    return "\n".join(lines) + "\n"


def figures(table: pd.DataFrame, out_dir: Path, cells: dict) -> list[Path]:
    """Grouped bars per terrain (the physical reading with 90 % intervals as error bars), raw indicators."""
    paths = []
    terrains, methods = list(dict.fromkeys(table.terrain)), list(dict.fromkeys(table.method))
    width = 0.8 / max(len(methods), 1)
    for reading in READINGS:
        fig, axes = plt.subplots(1, len(terrains), figsize=(4.5 * len(terrains), 3.6), squeeze=False, sharey=True)
        for ax, terrain in zip(axes[0], terrains, strict=True):
            sub = table[table.terrain == terrain].set_index("method")
            for i, m in enumerate(methods):
                if m in sub.index and np.isfinite(sub.loc[m, f"aggregate_{reading}"]):
                    heights = np.array([sub.loc[m, f"{t}_{reading}"] for t in TERMS])
                    ci = cells.get(terrain, {}).get(m, {})
                    err = np.abs(np.array([ci[f"{t}_{reading}"] for t in TERMS]).T - heights) \
                        if f"aggregate_{reading}" in ci else None
                    ax.bar([t + i * width for t in range(len(TERMS))], heights, width, yerr=err, capsize=2, label=m)
            ax.set_xticks([t + width * (len(methods) - 1) / 2 for t in range(len(TERMS))], TERMS)
            ax.set_title(terrain)
        axes[0][0].set_ylabel(f"penalty ({reading} normalisation, lower is better)")
        fig.legend(*axes[0][0].get_legend_handles_labels(), loc="upper center", ncol=len(methods), fontsize=8)
        fig.tight_layout(rect=(0, 0, 1, 0.9))
        paths.append(out_dir / f"penalties_{reading}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    fig, axes = plt.subplots(2, (len(INDICATORS) + 1) // 2, figsize=(12, 6.4), squeeze=False)
    for ax, name in zip(axes.flat, INDICATORS, strict=True):
        pivot = table.pivot(index="terrain", columns="method", values=name).reindex(index=terrains, columns=methods)
        pivot.plot.bar(ax=ax, legend=False, rot=0, width=0.8)
        title, unit = LABELS[name]
        ax.set_title(title, fontsize=11)
        ax.set_ylabel(unit, fontsize=10)
        ax.set_xlabel("")
        ax.tick_params(labelsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="upper center", ncol=len(methods), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    paths.append(out_dir / "raw_indicators.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def write_comparison(runs: pd.DataFrame, compare: dict, seed: int, out_dir: Path) -> tuple[dict, list[Path]]:
    """comparison.{csv,md,json} and the figures in ``out_dir`` (``compare``: the ``compare`` config, ``seed``
    the bootstrap's); returns (summary, paths)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    scales = {k: float(v) for k, v in compare["scales"].items()}
    flagged = degraded(runs)
    left_out, runs = runs[flagged], runs[~flagged]
    table = penalties(runs, scales, list(compare["paper_methods"]))
    cells, block = statistics(runs, scales, int(compare["bootstrap"]["resamples"]), seed)
    events = event_rows(runs, scales, float(compare["event_window_s"]))
    for frame, name in ((table, "comparison.csv"), (runs, "runs.csv")):
        with atomic_path(out_dir / name) as tmp:
            frame.to_csv(tmp, index=False)
    write_text(out_dir / "comparison.md", "".join(
        f"### Penalties, {reading} normalisation\n\n{markdown(table, reading, cells)}\n" for reading in READINGS))
    summary = {
        "aggregate": aggregate(table, "paper"),
        "aggregate_physical": aggregate(table, "physical"),
        "improvement_pct": {a: {b: finite_or_none(v) for b, v in row.items()}
                            for a, row in improvements(aggregate(table, "paper")).items()},
        "paper_methods": list(compare["paper_methods"]),
        "terrains": {t: {r.method: {**{f"{term}_{reading}": finite_or_none(r[f"{term}_{reading}"]) for term in TERMS
                                       for reading in READINGS},
                                    **{k: float(r[k]) for k in INDICATORS}, "success_rate": float(r.success_rate),
                                    "repeats": int(r.repeats), "ci90": cells.get(t, {}).get(r.method, {})}
                         for _, r in sub.iterrows()} for t, sub in table.groupby("terrain", sort=False)},
        "statistics": block,
        "events": event_summary(events, int(compare["bootstrap"]["resamples"]), seed) if len(events) else {},
        "reference_gap": reference_gap(runs, scales, int(compare["bootstrap"]["resamples"]), seed),
        "event_window_s": float(compare["event_window_s"]),
        "scales": scales, "pairs": {k: list(v) for k, v in PAIRS.items()},
    }
    if len(left_out):  # with their repeat's pairs: statistics pair only the repeats every method finished
        summary["excluded_degraded"] = [{"terrain": r.terrain, "method": r.method, "repeat": int(r.repeat),
                                         "job": str(r.job), "adapt_errors": int(r.adapt_errors)}
                                        for r in left_out.itertuples()]
    write_text(out_dir / "comparison.json", json.dumps(summary, indent=1, sort_keys=True) + "\n")
    paths = [out_dir / f for f in ("comparison.csv", "comparison.md", "comparison.json", "runs.csv")]
    return summary, paths + figures(table, out_dir, cells)


def write_sensitivity(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
                      out_dir: Path) -> tuple[dict, list[Path]]:
    """The one-at-a-time sensitivity of a class's edits (``+experiment=sensitivity_<class>``): for each probe
    (the edited keys, ``probe``; ``[]`` is λ_0), the physical penalty and its paired difference to λ_0 on
    the same repeats, as sensitivity.{json,md} in ``out_dir``; returns (summary, paths)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = runs.rename(columns={"method": "controller"}).assign(method=runs["probe"])
    pairs = paired_runs(runs, scales)
    base = pairs[pairs.method == "[]"].set_index("repeat")
    if base.empty:
        raise InputError("sensitivity: no λ_0 jobs (controller.oracle_keys=[]) to compare the probes with")
    idx = resample_indices(np.zeros(len(base)), resamples, seed)
    probes = {}
    for probe, group in pairs.groupby("method", sort=False):
        g = group.set_index("repeat").loc[base.index]
        probes[probe] = {"episodes": len(g), "success_rate": float(g.success.mean()),
                         **{c: mean_with_interval(g[c].to_numpy(), idx) for c in PHYSICAL},
                         "improvement_physical_pct": improvement_pct(g.aggregate_physical.to_numpy(),
                                                                     base.aggregate_physical.to_numpy(), idx),
                         "time_to_goal_s": finite_or_none(g["time_to_goal_s"].mean())
                         if "time_to_goal_s" in g else None}
    summary = {"terrain": str(runs.terrain.iloc[0]), "class": str(runs["oracle_class"].iloc[0]),
               "repeats": sorted(int(r) for r in base.index), "probes": probes,
               "interval": f"90 % percentile bootstrap over paired repeats ({resamples} resamples)"}
    write_text(out_dir / "sensitivity.json", json.dumps(summary, indent=1, sort_keys=True) + "\n")
    lines = [f"### Sensitivity of the {summary['class']} edits on {summary['terrain']} ({len(base)} paired repeats)",
             "", "| probe | success | aggregate (physical) | improvement vs λ_0 [90 % CI] |", "|---|---|---|---|"]
    for probe, r in probes.items():
        imp = r["improvement_physical_pct"]
        lines.append(f"| {probe} | {r['success_rate']:.2f} | {r['aggregate_physical']['mean']:.3f} | "
                     f"{imp['mean']:+.1f} % [{imp['ci90'][0]:+.1f}, {imp['ci90'][1]:+.1f}] |")
    write_text(out_dir / "sensitivity.md", "\n".join(lines) + "\n")
    return summary, [out_dir / "sensitivity.json", out_dir / "sensitivity.md"]


def write_tuning(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
                 out_dir: Path) -> tuple[list[dict], list[Path]]:
    """A tuning multirun's configurations against the geometric controller on the same seeds
    (``configuration_gaps``), ranked, as tuning.{json,md} in ``out_dir``; returns (ranking, paths)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ranking = configuration_gaps(runs, scales, resamples, seed)
    write_text(out_dir / "tuning.json", json.dumps(ranking, indent=1, sort_keys=True) + "\n")
    terrains = list(dict.fromkeys(runs.terrain))

    def seconds(value: float | None) -> str:
        return "–" if value is None else f"{value:.1f}"

    lines = ["### Configurations against the geometric controller (geometric − configuration, physical "
             "aggregate; ≥ 0: not worse)", "",
             f"| configuration | all | {' | '.join(terrains)} | Stability | Swing | Shock | success | "
             "time to goal (s) |",
             "|---" * (len(terrains) + 7) + "|"]
    for r in ranking:
        flag = " (fewer successes)" if r["fewer_successes"] else ""
        lines.append(f"| {r['configuration'] or '(the config)'} | {gap_cell(r['aggregate'])} | "
                     + " | ".join(gap_cell(r["by_terrain"][t]) if t in r["by_terrain"] else "–" for t in terrains)
                     + " | " + " | ".join(f"{r['terms'][t]['mean']:+.3f}" if r["terms"][t]["mean"] is not None
                                          else "–" for t in ("stability", "swing", "shock"))
                     + f" | {r['success_rate']['method']:.2f}{flag} | {seconds(r['time_to_goal_s']['method'])} |")
    if ranking:
        ref = ranking[0]
        lines += ["", f"geometric on the same seeds: success {ref['success_rate']['reference']:.2f}, time to goal "
                  f"{seconds(ref['time_to_goal_s']['reference'])} s; pairs per configuration "
                  f"{ref['aggregate']['pairs']}; 90 % paired-bootstrap intervals ({resamples} resamples)."]
    write_text(out_dir / "tuning.md", "\n".join(lines) + "\n")
    return ranking, [out_dir / "tuning.json", out_dir / "tuning.md"]


def regulator_statistics(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
                         reference: str = "rules") -> tuple[dict, dict]:
    """The adaptive controller under each regulator (``runs.method`` = the regulator's name, beside
    ``nmpc_fixed`` and ``nmpc_freeze_only``): ``statistics`` on the same paired seeds, improvements over
    ``reference`` and of every other regulator over every row."""
    others = tuple(m for m in dict.fromkeys(runs.method) if m not in (reference, "nmpc_fixed", "nmpc_freeze_only"))
    return statistics(runs, scales, resamples, seed, ours=others or reference, reference=reference)


CONTRASTS = {"time_to_goal_s": "time to goal (s)", "shock_physical": "shock (physical)",
             "aggregate_physical": "physical aggregate"}


def preference_contrasts(runs: pd.DataFrame, scales: dict[str, float], resamples: int, seed: int,
                         faster: str = "hurry", gentler: str = "fragile") -> dict:
    """Per answerer (``runs.answerer``): the paired differences between its episodes under two operator
    preferences (``runs.preference``) on the same (terrain, repeat). Time to goal as ``faster`` − ``gentler``
    (negative: the hurried robot arrives sooner), the shock and the physical aggregate as ``gentler`` −
    ``faster`` (negative: the careful robot is gentler), each a mean with its 90 % paired-bootstrap interval,
    terrains as strata. An answerer *follows* the words when both the time and the shock intervals lie below
    zero. A pair where either run missed the goal has no time difference and is left out of that one; how
    many runs under each preference reached it is reported beside (a robot that stalls is gentle too)."""
    runs = runs.assign(**pd.DataFrame([physical_terms(r, scales) for r in runs.to_dict("records")],
                                      index=runs.index))
    out = {}
    for answerer, group in runs.groupby("answerer", sort=False):
        a = group[group.preference == faster].set_index(["terrain", "repeat"])
        b = group[group.preference == gentler].set_index(["terrain", "repeat"])
        keys = [k for k in a.index if k in b.index]
        a, b = a.loc[keys], b.loc[keys]
        result = {"pairs": len(keys), "reached_goal": {faster: int(a.success.astype(bool).sum()),
                                                        gentler: int(b.success.astype(bool).sum())}}
        for column in CONTRASTS:
            diff = (a[column] - b[column] if column == "time_to_goal_s" else b[column] - a[column]).to_numpy(float)
            keep = np.isfinite(diff)
            strata = np.array([k[0] for k, ok in zip(keys, keep, strict=True) if ok])
            idx = resample_indices(strata, resamples, seed)
            result[column] = mean_with_interval(diff[keep], idx) if keep.any() else {"mean": None, "ci90": None,
                                                                                     "n": 0}
        result["follows"] = all(result[c]["ci90"] is not None and result[c]["ci90"][1] < 0
                                for c in ("time_to_goal_s", "shock_physical"))
        out[str(answerer)] = result
    return out
