"""The results contract: every stage returns a flat mapping of headline values.

Values are numbers, booleans or strings. Anything that depends on wall-clock time is named with
the prefix ``wall_`` (in the last dot-separated segment, so ``imu.wall_analysis_s`` counts too), so
determinism checks can drop those keys and compare the rest exactly.
"""

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError

Scalar = bool | int | float | str
METRICS_FILE = "metrics.json"


def is_wall_clock(key: str) -> bool:
    return key.rsplit(".", 1)[-1].startswith("wall_")


def validate_metrics(metrics: Mapping[str, object]) -> dict[str, Scalar]:
    """Return a plain-Python copy, rejecting nested values, NaN/inf and non-scalar types."""
    clean: dict[str, Scalar] = {}
    for key, value in metrics.items():
        if not isinstance(key, str) or not key:
            raise PipelineError(f"metrics key {key!r} is not a non-empty string")
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool | str):
            clean[key] = value
        elif isinstance(value, int | float):
            if not math.isfinite(value):
                raise PipelineError(f"metric {key!r} is {value}; metrics must be finite")
            clean[key] = value
        else:
            raise PipelineError(f"metric {key!r} has type {type(value).__name__}; expected number, bool or str")
    return clean


def write_metrics(out_dir: Path, metrics: Mapping[str, object]) -> Path:
    path = Path(out_dir) / METRICS_FILE
    path.write_text(json.dumps(validate_metrics(metrics), indent=2, sort_keys=True) + "\n")
    return path


def read_metrics(out_dir: Path) -> dict[str, Scalar]:
    return json.loads((Path(out_dir) / METRICS_FILE).read_text())


def deterministic_part(metrics: Mapping[str, Scalar]) -> dict[str, Scalar]:
    return {k: v for k, v in metrics.items() if not is_wall_clock(k)}


def sweep_rows(sweep_dir: Path) -> list[dict[str, Scalar]]:
    """One row per finished job of a multirun: job number, its overrides, its metrics."""
    import yaml

    rows = []
    jobs = [p for p in Path(sweep_dir).iterdir() if (p / METRICS_FILE).exists()]
    for job in sorted(jobs, key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name)):
        overrides_file = job / ".hydra" / "overrides.yaml"
        overrides = yaml.safe_load(overrides_file.read_text()) if overrides_file.exists() else []
        rows.append({"job": job.name, "overrides": " ".join(overrides), **read_metrics(job)})
    return rows


def write_table(rows: list[dict[str, Scalar]], stem: Path) -> list[Path]:
    """``stem.csv`` and ``stem.md`` with the union of the rows' keys as columns."""
    import csv

    columns = list(dict.fromkeys(k for row in rows for k in row))
    csv_path, md_path = stem.with_suffix(".csv"), stem.with_suffix(".md")
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)

    def cell(v: object) -> str:
        return f"{v:.4g}" if isinstance(v, float) else ("" if v is None else str(v))

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(c)) for c in columns) + " |" for row in rows]
    md_path.write_text("\n".join(lines) + "\n")
    return [csv_path, md_path]
