"""The Table II analogue from a controller multirun: penalties per terrain and method, the aggregate
and the improvements, as CSV, Markdown, JSON and figures (grouped bars, raw indicators)."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd

from pipeline.errors import InputError
from pipeline.metrics.indicators import LABELS
from pipeline.metrics.penalties import INDICATORS, PAIRS, TERMS, aggregate, finite_or_none, improvements, penalties
from pipeline.results import sweep_rows

READINGS = ("paper", "physical")


def runs_of(sweep_dir: Path) -> pd.DataFrame:
    """One row per finished control episode of the sweep: terrain, method, seed, indicators, success."""
    rows = [r for r in sweep_rows(sweep_dir) if {"controller", "terrain", *INDICATORS} <= set(r)]
    if not rows:
        raise InputError(f"{sweep_dir}: no finished stage=control jobs (metrics.json with controller, terrain and "
                         "the raw indicators)")
    runs = pd.DataFrame(rows).rename(columns={"controller": "method"})
    runs["success"] = runs["success"].astype(float)
    return runs


def markdown(table: pd.DataFrame, reading: str) -> str:
    lines = ["| Terrain | Method | Stability | Swing | Shock | Aggregate | success | repeats |", "|---" * 8 + "|"]
    for _, r in table.iterrows():
        cells = [f"{r[f'{t}_{reading}']:.3g}" for t in TERMS]
        lines.append(f"| {r.terrain} | {r.method} | {' | '.join(cells)} | {r.success_rate:.2f} | {r.repeats} |")
    return "\n".join(lines) + "\n"


def figures(table: pd.DataFrame, out_dir: Path) -> list[Path]:
    paths = []
    terrains, methods = list(dict.fromkeys(table.terrain)), list(dict.fromkeys(table.method))
    width = 0.8 / max(len(methods), 1)
    for reading in READINGS:
        fig, axes = plt.subplots(1, len(terrains), figsize=(4.5 * len(terrains), 3.6), squeeze=False, sharey=True)
        for ax, terrain in zip(axes[0], terrains, strict=True):
            sub = table[table.terrain == terrain].set_index("method")
            for i, m in enumerate(methods):
                if m in sub.index:
                    ax.bar([t + i * width for t in range(len(TERMS))], [sub.loc[m, f"{t}_{reading}"] for t in TERMS],
                           width, label=m)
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


def write_comparison(runs: pd.DataFrame, scales: dict[str, float], out_dir: Path) -> tuple[dict, list[Path]]:
    """comparison.{csv,md,json} and the figures in ``out_dir``; returns (summary, paths)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    table = penalties(runs, scales)
    table.to_csv(out_dir / "comparison.csv", index=False)
    runs.to_csv(out_dir / "runs.csv", index=False)
    (out_dir / "comparison.md").write_text("".join(
        f"### Penalties, {reading} normalisation\n\n{markdown(table, reading)}\n" for reading in READINGS))
    summary = {
        "aggregate": aggregate(table, "paper"),
        "aggregate_physical": aggregate(table, "physical"),
        "improvement_pct": {a: {b: finite_or_none(v) for b, v in row.items()}
                            for a, row in improvements(aggregate(table, "paper")).items()},
        "terrains": {t: {r.method: {**{f"{term}_{reading}": float(r[f"{term}_{reading}"]) for term in TERMS
                                       for reading in READINGS},
                                    **{k: float(r[k]) for k in INDICATORS}, "success_rate": float(r.success_rate),
                                    "repeats": int(r.repeats)}
                         for _, r in sub.iterrows()} for t, sub in table.groupby("terrain", sort=False)},
        "scales": dict(scales), "pairs": {k: list(v) for k, v in PAIRS.items()},
    }
    (out_dir / "comparison.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    paths = [out_dir / f for f in ("comparison.csv", "comparison.md", "comparison.json", "runs.csv")]
    return summary, paths + figures(table, out_dir)
