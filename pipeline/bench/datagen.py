"""bench=datagen: wall time for ``data.samples`` (default 5k) samples on ``data.workers`` processes.

Target ≤ 60 s on 2 cores. The dataset itself is discarded: stage=datagen is what keeps one.
"""

import time
from pathlib import Path

from omegaconf import DictConfig

from pipeline.stages.datagen import generate

Row = tuple[str, float | int | str, str]


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | bool], list[Row]]:
    t0 = time.perf_counter()
    data = generate(cfg)
    wall = time.perf_counter() - t0
    target = float(cfg.bench.target_s)
    metrics = {"samples": data.n, "episodes": data.card["episodes"], "workers": int(cfg.data.workers),
               "wall_generation_s": wall, "wall_samples_per_s": data.n / wall, "wall_target_s": target,
               "wall_meets_target": bool(wall <= target)}
    rows: list[Row] = [("samples (episodes)", f"{data.n} ({data.card['episodes']})", ""),
                       ("worker processes", int(cfg.data.workers), ""),
                       ("generation", wall, f"s (target ≤ {target:g})"), ("throughput", data.n / wall, "samples/s")]
    return metrics, rows
