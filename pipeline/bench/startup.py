"""bench=startup: how long a user waits before a stage starts working.

Imports are timed in fresh interpreters (a warm ``sys.modules`` would hide them); so is the console
script with no arguments (the short help; target ≤ 2 s) and with ``--help`` (Hydra's, which composes).
Composition of the primary config is timed in-process with Hydra's compose API, first call separately.
"""

import statistics
import subprocess
import sys
import time
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

from pipeline import CONF_DIR
from pipeline.progress import progress_iter

Row = tuple[str, float | int | str, str]


def _import_seconds(module: str) -> float:
    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def _command_seconds(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - t


def _compose_seconds(overrides: list[str]) -> float:
    GlobalHydra.instance().clear()
    t = time.perf_counter()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        compose("config", overrides=overrides)
    return time.perf_counter() - t


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int], list[Row]]:
    b = cfg.bench
    metrics: dict[str, float | int] = {"repeats": int(b.repeats), "compose_repeats": int(b.compose_repeats)}
    rows: list[Row] = []
    for module in progress_iter(list(b.modules), "import (fresh interpreter)", "module"):
        times = [_import_seconds(module) for _ in range(int(b.repeats))]
        key = module.replace(".", "_")
        metrics[f"wall_import_{key}_s_median"] = statistics.median(times)
        rows.append((f"import {module} (median of {len(times)})", statistics.median(times), "s"))

    script = str(Path(sys.executable).with_name("lgnmpc"))
    for label, args in (("lgnmpc (no arguments: the short help)", [script]), ("lgnmpc --help", [script, "--help"])):
        times = [_command_seconds(args) for _ in progress_iter(range(int(b.repeats)), label, "run")]
        key = "help" if "--help" in args else "no_args"
        metrics[f"wall_lgnmpc_{key}_s_median"] = statistics.median(times)
        rows.append((f"{label} (median of {len(times)})", statistics.median(times), "s"))

    # Compose as the app does; restore Hydra's global state for the running job afterwards.
    saved = GlobalHydra.instance().hydra if GlobalHydra.instance().is_initialized() else None
    try:
        first = _compose_seconds(["stage=bench"])
        repeats = range(int(b.compose_repeats))
        rest = [_compose_seconds(["stage=bench"]) for _ in progress_iter(repeats, "compose", "compose")]
    finally:
        GlobalHydra.instance().clear()
        if saved is not None:
            GlobalHydra.instance().initialize(saved)
    metrics["wall_compose_first_ms"] = first * 1e3
    metrics["wall_compose_ms_median"] = statistics.median(rest) * 1e3
    rows += [("compose primary config, first", first * 1e3, "ms"),
             (f"compose primary config (median of {len(rest)})", statistics.median(rest) * 1e3, "ms")]
    return metrics, rows
