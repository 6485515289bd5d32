"""Stage ``bench``: run the benchmark named by ``bench=<name>``, print its table, return its numbers.

Each benchmark module exposes ``run(cfg, out_dir) -> (metrics, rows)``, rows being
(quantity, value, unit) for the printed table. Speed targets live here, never in timed unit tests.
"""

import importlib
from pathlib import Path

from omegaconf import DictConfig
from rich.console import Console
from rich.table import Table

from pipeline.errors import ConfigError
from pipeline.results import Scalar, write_text
from pipeline.tracking.mlflow import MlflowRun

BENCHMARKS: dict[str, str] = {
    "startup": "pipeline.bench.startup",
    "imu": "pipeline.bench.imu",
    "sim": "pipeline.bench.sim",
    "datagen": "pipeline.bench.datagen",
    "train": "pipeline.bench.train",
    "nmpc": "pipeline.bench.nmpc",
    "cache": "pipeline.bench.cache",
    "llm": "pipeline.bench.llm",
    "llm_eval": "pipeline.bench.llm_eval",
    "episode": "pipeline.bench.episode",
}


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    name = cfg.bench.name
    if name not in BENCHMARKS:
        raise ConfigError(f"bench={name!r} is not implemented; available: {', '.join(sorted(BENCHMARKS))}")
    metrics, rows = importlib.import_module(BENCHMARKS[name]).run(cfg, out_dir)
    table = Table(title=f"bench={name}")
    for col in ("quantity", "value", "unit"):
        table.add_column(col)
    for quantity, value, unit in rows:
        table.add_row(quantity, f"{value:.4g}" if isinstance(value, float) else str(value), unit)
    Console().print(table)
    write_text(out_dir / "table.txt", "\n".join(f"{q}\t{v}\t{u}" for q, v, u in rows) + "\n")
    return {"bench": name, **metrics}
