"""Stage ``verify``: re-run the rows of a ledger offline in strict replay and compare them exactly.

``python -m pipeline stage=verify [verify.limit=N] [verify.section=comparison] [verify.controller=…]``
(``make verify``). Each row of ``verify.ledger`` (``reports/runs.csv``) is composed again from its
columns and overrides, with ``llm.cache.mode=replay`` over a fresh local cache that holds only the
committed records ``verify.records`` — a recorded-but-uncommitted answer cannot hide a miss — and
run in this process; models, datasets and policies it needs are rebuilt from config when the stores
lack them. Every deterministic metric (``wall_…`` keys are never compared) and the sequence of cache
keys must be identical to the ledger's text. A table (``verify.md``/``.csv``) lists each row as
identical, differing (with the first differing metric) or missing a cache answer; any row that is not
identical fails the job (exit 2), naming the command that regenerates the ledger.
"""

import itertools
import logging
import signal
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

from pipeline.adapt.cache import CacheMiss
from pipeline.baselines.ppo import untrusted_checkpoint
from pipeline.errors import ConfigError, PipelineError, first_line
from pipeline.progress import Progress
from pipeline.results import (
    LEDGER_COLUMNS,
    Scalar,
    deterministic_part,
    is_wall_clock,
    iter_ledger,
    ledger_cell,
    llm_keys,
    write_metrics,
    write_table,
)
from pipeline.stages import build_missing, check_job, run_stage
from pipeline.tracking.ledger import SECTION_STAGE, rerun_overrides
from pipeline.tracking.mlflow import MlflowRun

log = logging.getLogger(__name__)
# The verify job's own overrides that also hold for its rows: where things are stored and logged.
_PASSED_ON = ("tracking.", "paths.")
# What a ledger row may not set: trust is the user's to give, by hand, never a file's.
_NOT_FROM_A_LEDGER = ("controller.trust_checkpoint",)


class VerificationFailed(PipelineError):
    """Rows of the ledger did not reproduce."""


class RowTimeout(BaseException):
    """A row ran past ``verify.row_timeout_s`` (a BaseException, as Ctrl-C is: no ``except Exception`` in
    the episode's code may swallow it)."""


def selected(rows: Iterable[dict[str, str]], v: DictConfig) -> list[tuple[int, dict[str, str]]]:
    """(ledger row number, counted from 1 as the report cites them, row) of the rows ``verify.section``/
    ``controller``/``limit`` select, reading no further than the last one taken."""
    picked = ((i, r) for i, r in enumerate(rows, start=1) if (not v.section or r["section"] == v.section)
              and (not v.controller or r["controller"] == v.controller))
    return list(itertools.islice(picked, int(v.limit)) if v.limit is not None else picked)


def row_config(number: int, overrides: list[str]) -> DictConfig:
    """The row's composed config, vetted as a job's own would be: one ``ConfigError`` naming the row."""
    for override in overrides:
        if override.partition("=")[0].lstrip("+~") in _NOT_FROM_A_LEDGER:
            raise ConfigError(f"ledger row {number}: its overrides set {override.partition('=')[0]}, which only a "
                              "user may set (re-run that row by hand to trust its file)")
    try:
        cfg = compose(config_name="config", overrides=overrides)
        check_job(cfg)
        checkpoint = OmegaConf.select(cfg, "controller.checkpoint", default=None)
        trusted = bool(OmegaConf.select(cfg, "controller.trust_checkpoint", default=False))
        if why := untrusted_checkpoint(checkpoint, trusted, Path(cfg.ppo.store)):  # before any file of the row opens
            raise ConfigError(why)
    except (HydraException, PipelineError) as exc:
        raise ConfigError(f"ledger row {number}: {first_line(exc, 1000)}") from None
    return cfg


@contextmanager
def wall_limit(seconds: float, what: str) -> Iterator[None]:
    """``RowTimeout`` once ``seconds`` of wall time have passed (SIGALRM: verify runs in the main thread)."""
    def expire(_signum, _frame) -> None:
        raise RowTimeout(f"{what} ran past verify.row_timeout_s={seconds:g} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def differences(row: dict[str, str], metrics: dict[str, Scalar], keys: list[str]) -> list[str]:
    """Every metric (and the cache key sequence) that is not what the ledger says, as 'name: old → new'."""
    found = [] if " ".join(keys) == row["llm_keys"] else ["llm_keys: the cache keys differ"]
    columns = [c for c in row if c not in LEDGER_COLUMNS and not is_wall_clock(c)]
    found += [f"{c}: {row[c]} → {new}" for c in columns if row[c] != (new := ledger_cell(metrics.get(c)))]
    found += [f"{c}: (not in the ledger) → {metrics[c]}" for c in deterministic_part(metrics) if c not in row]
    return found


def check(number: int, row: dict[str, str], cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    passed_on = [o for o in HydraConfig.get().overrides.task if o.lstrip("+").startswith(_PASSED_ON)]
    overrides = [*rerun_overrides(row, number), *passed_on, "llm.cache.mode=replay",
                 f"llm.cache.dir={out_dir / 'cache'}", f"llm.cache.records={cfg.verify.records}"]
    row_cfg = row_config(number, overrides)
    stage = SECTION_STAGE[row["section"]]
    result: dict[str, Scalar] = {"row": number, "section": row["section"], "terrain": row["terrain"],
                                 "controller": row["controller"], "repeat": row["repeat"]}
    try:
        with run.child(f"verify/{number}") as child:  # a miss ends the row's run FAILED, with the key
            build_missing(row_cfg, stage, out_dir, child, build=True)  # a rebuild is not the row's time
            with wall_limit(float(cfg.verify.row_timeout_s), f"row {number}"):
                metrics = run_stage(stage, row_cfg, out_dir, child)
    except CacheMiss as miss:
        return result | {"status": "cache miss", "detail": str(miss)[:300]}
    except RowTimeout as late:
        return result | {"status": "timed out", "detail": str(late)}
    found = differences(row, metrics, llm_keys(out_dir))
    return result | {"status": "differs" if found else "identical", "detail": found[0][:300] if found else ""}


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    v = cfg.verify
    rows = selected(iter_ledger(Path(v.ledger)), v)
    if not rows:
        raise PipelineError(f"verify: no ledger rows in {v.ledger} match section={v.section} controller={v.controller}")
    results: list[dict[str, Scalar]] = []
    with Progress(len(rows), "verify", "row") as bar:
        for number, row in rows:
            results.append(check(number, row, cfg, out_dir / "rows" / f"{number:03d}", run))
            tables = write_table(results, out_dir / "verify")  # each row as it ends: an interrupt keeps them
            bar.set(len(results), identical=sum(r["status"] == "identical" for r in results))
        bar.close(f"{sum(r['status'] == 'identical' for r in results)} of {len(results)} identical")
    for path in tables:
        run.log_artifact(path)
    print(tables[1].read_text(), end="")
    counts = {s: sum(r["status"] == s for r in results) for s in ("identical", "differs", "cache miss", "timed out")}
    metrics: dict[str, Scalar] = {"ledger": str(v.ledger), "rows_checked": len(results),
                                  "rows_identical": counts["identical"], "rows_differing": counts["differs"],
                                  "cache_misses": counts["cache miss"], "rows_timed_out": counts["timed out"]}
    if counts["identical"] < len(results):
        write_metrics(out_dir, metrics)
        first = next(r for r in results if r["status"] != "identical")
        raise VerificationFailed(
            f"verify: {counts['differs']} of {len(results)} row(s) of {v.ledger} differ, {counts['cache miss']} "
            f"miss the cache and {counts['timed out']} ran out of time (first: row {first['row']} "
            f"{first['section']}/{first['terrain']}/{first['controller']} repeat {first['repeat']}: "
            f"{first['detail']}); table in {tables[1]}. If the change is intended, "
            f"regenerate the ledger with `{v.regenerate}`")
    return metrics
