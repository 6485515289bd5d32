"""Where a job's wall time goes: named phases, the wall seconds spent in each, kept per process and
written into the job folder as ``timing.json`` when the job ends (``bench=episode`` reads it).

Wall-clock numbers, so they never enter ``metrics.json``: two runs of one config differ in them. A phase
inside another is named below it (``loop.controller`` within ``loop``). ``before_job`` is what a job
waited for before its first line ran: in a fresh process its interpreter and imports; in a multirun
worker's later job, the dispatch since its previous job ended (and the composition, under a launcher that
composes in the worker: Hydra's joblib, not ``local_parallel``).
"""

import os
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

_spent: dict[str, float] = defaultdict(float)
_main_start: float | None = None  # perf_counter as the entry point began
_previous_end: float | None = None  # perf_counter when this process's previous job ended
_jobs_ended = 0


def process_age() -> float:
    """Seconds since this process started (Linux: its start tick in /proc, 10 ms resolution); 0 elsewhere."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rpartition(")")[2].split()[19])
    except (OSError, ValueError, IndexError):
        return 0.0
    return max(time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK"), 0.0)


def main_started() -> None:
    global _main_start
    _main_start = time.perf_counter()


def start_job(single_run: bool) -> None:
    """A job begins: forget the last job's phases. In a single run, the time since ``main_started`` is
    Hydra's composition (``compose``), kept apart from the interpreter and imports before it."""
    _spent.clear()
    now = time.perf_counter()
    waited = process_age() if _previous_end is None else now - _previous_end
    if single_run and _main_start is not None and _previous_end is None:
        _spent["compose"] = now - _main_start
        waited -= now - _main_start
    _spent["before_job"] = max(waited, 0.0)


def add(name: str, seconds: float) -> None:
    _spent[name] += seconds


@contextmanager
def phase(name: str) -> Iterator[None]:
    t = time.perf_counter()
    try:
        yield
    finally:
        add(name, time.perf_counter() - t)


def end_job() -> dict[str, float]:
    """This job's phases (seconds) and how many jobs this process ran before it (``earlier_jobs``); the
    next job in this process counts from now."""
    global _previous_end, _jobs_ended
    _previous_end = time.perf_counter()
    _jobs_ended += 1
    return {**_spent, "earlier_jobs": _jobs_ended - 1}
