"""bench=episode: where one control job's wall time goes, from each job's own ``timing.json``.

The same job (``bench.controller`` on ``bench.terrain``) runs twice as a user runs it: once alone, in a
fresh process (after one job that creates the MLflow database, so schema creation is not counted), and
``bench.multirun_jobs`` times as repeats of a 2-worker ``local_parallel`` multirun. The split: before the job
(interpreter and imports, or in a worker the dispatch: the launcher sends the sweeper's composition),
compose, imports, tracking set-up, build (terrain and controller), the episode loop (physics, controller,
recording), artifacts and finish.
Targets, for a later job of the multirun (one whose worker ran a job before): overhead (everything but
the loop) ≤ ``bench.target_overhead`` × the loop, recording ≤ ``bench.target_recording`` of the loop.
"""

import logging
import statistics
import subprocess
import sys
import time
from pathlib import Path

from omegaconf import DictConfig

from pipeline.errors import PipelineError
from pipeline.results import TIMING_FILE, read_timing

log = logging.getLogger(__name__)
Row = tuple[str, float | int | str, str]
TOP = ("before_job", "compose", "imports", "tracking", "build", "loop", "artifacts", "finish")


def _lgnmpc(args: list[str], out_dir: Path) -> float:
    """One command of the entry point, its wall seconds; a failure is one error with its last line."""
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline", *args, f"tracking.mlflow.uri=sqlite:///{out_dir}/mlflow.db"],
                          capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise PipelineError(f"bench=episode: `lgnmpc {' '.join(args)}` exited {done.returncode}: {last}")
    return time.perf_counter() - t


def split(phases: dict[str, float]) -> dict[str, float]:
    """A job's phases with the loop divided (physics = loop − controller − recording) and its totals."""
    loop = phases.get("loop", 0.0)
    controller, recording = phases.get("loop.controller", 0.0), phases.get("loop.recording", 0.0)
    total = sum(phases.get(k, 0.0) for k in TOP)
    return {**{k: phases.get(k, 0.0) for k in TOP}, "loop_physics": loop - controller - recording,
            "loop_controller": controller, "loop_recording": recording, "total": total,
            "overhead": total - loop, "overhead_per_loop": (total - loop) / loop if loop > 0 else float("inf"),
            "recording_share": recording / loop if loop > 0 else float("inf")}


def _rows(label: str, s: dict[str, float]) -> list[Row]:
    parts = [*TOP[:5], "loop_physics", "loop_controller", "loop_recording", *TOP[6:]]
    return ([(f"{label}: {k.replace('_', ' ')}", s[k], "s") for k in parts]
            + [(f"{label}: overhead / loop", s["overhead_per_loop"], "×"),
               (f"{label}: recording / loop", s["recording_share"], "")])


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | bool], list[Row]]:
    b = cfg.bench
    job = [f"controller={b.controller}", f"terrain={b.terrain}", *b.overrides]
    log.info("bench=episode: a first job creates the MLflow database")
    _lgnmpc(["stage=control", "controller=geometric", "terrain=block", *b.overrides, f"hydra.run.dir={out_dir}/first"],
            out_dir)
    log.info("bench=episode: the single run")
    single_wall = _lgnmpc(["stage=control", *job, f"hydra.run.dir={out_dir}/single"], out_dir)
    n = int(b.multirun_jobs)
    log.info("bench=episode: the multirun, %d jobs on 2 workers", n)
    multirun_wall = _lgnmpc(["-m", "stage=control", *job, f"repeat=range(0,{n})", "hydra/launcher=local_parallel",
                             f"hydra.sweep.dir={out_dir}/multirun"], out_dir)
    single = split(read_timing(out_dir / "single"))
    jobs = [read_timing(d.parent) for d in sorted((out_dir / "multirun").glob(f"*/{TIMING_FILE}"))]
    later = [split(j) for j in jobs if j.get("earlier_jobs", 0) >= 1]
    first = [split(j) for j in jobs if j.get("earlier_jobs", 0) == 0]
    if not later:
        raise PipelineError(f"bench=episode: no multirun job ran after another in its worker ({len(jobs)} jobs)")
    median = {k: statistics.median(s[k] for s in later) for k in later[0]}
    first_median = {k: statistics.median(s[k] for s in first) for k in first[0]} if first else None
    overhead_ok = median["overhead_per_loop"] <= float(b.target_overhead)
    recording_ok = median["recording_share"] <= float(b.target_recording)
    metrics: dict[str, float | int | bool] = {
        "multirun_jobs": len(jobs), "multirun_later_jobs": len(later),
        "wall_single_process_s": single_wall, "wall_multirun_s": multirun_wall,
        **{f"wall_single_{k}": v for k, v in single.items()},
        **{f"wall_multirun_{k}": v for k, v in median.items()},
        **({f"wall_multirun_first_{k}": v for k, v in first_median.items()} if first_median else {}),
        "wall_meets_overhead_target": overhead_ok, "wall_meets_recording_target": recording_ok}
    rows: list[Row] = [("single run: the process, as the shell saw it", single_wall, "s"), *_rows("single run", single),
                       (f"multirun: {len(jobs)} jobs on 2 workers, as the shell saw it", multirun_wall, "s"),
                       *_rows(f"multirun, median of {len(later)} later jobs", median)]
    if first_median:
        rows += [(f"multirun, median of {len(first)} first jobs: total", first_median["total"], "s"),
                 (f"multirun, median of {len(first)} first jobs: before the job", first_median["before_job"], "s")]
    for what, target, ok in (("overhead / loop", b.target_overhead, overhead_ok),
                             ("recording / loop", b.target_recording, recording_ok)):
        rows.append((f"target: {what} (later multirun job)", f"≤ {target} ({'met' if ok else 'MISSED'})", ""))
    return metrics, rows
