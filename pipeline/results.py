"""The results contract, and the one home of every format a job folder holds: each is written and read here.

Every stage returns a flat mapping of headline values (``metrics.json``). Values are numbers, booleans or
strings. Anything that depends on wall-clock time is named with the prefix ``wall_`` (in the last
dot-separated segment, so ``imu.wall_analysis_s`` counts too), so determinism checks can drop those keys
and compare the rest exactly. Beside it: ``timing.json``, the adaptation log (``Update``), overrides in a
table cell, the per-episode ledger with its row numbers, and the canonical JSON that cache keys and
content hashes are taken of.
"""

import json
import math
import os
import shlex
import shutil
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import PipelineError

Scalar = bool | int | float | str
# The files of a job folder that other stages read back.
METRICS_FILE = "metrics.json"
TIMING_FILE = "timing.json"  # where the job's wall time went (``pipeline.timing``): never compared
ADAPTATION_FILE = "adaptation.jsonl"  # the adaptive controller's regulator passes, one ``Update`` a line
INDICATORS_FILE = "indicators.npz"  # an episode's indicator signals (eqs. 20–24) against time and x
EPISODE_FILE = "episode.npz"  # an episode's control-rate log: t, state, command, height sequence, history, rates
OVERRIDES_FILE = ".hydra/overrides.yaml"  # the job's command-line overrides (Hydra's)


def canonical(value: Any, where: str = "value") -> Any:
    """JSON-ready value with one spelling per meaning: 0 == 0.0, numpy scalars as Python numbers; NaN, ±inf
    and non-JSON types are errors naming ``where``."""
    if hasattr(value, "item") and not isinstance(value, str | bytes):  # numpy scalar
        value = value.item()
    if isinstance(value, dict):
        return {str(k): canonical(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [canonical(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int | float):
        try:
            number = float(value)
        except OverflowError:  # an integer of hundreds of digits
            raise ValueError(f"{where}: an integer of {len(str(value))} digits is out of range") from None
        if not math.isfinite(number):
            raise ValueError(f"{where}: {value!r} is not a finite number")
        return int(number) if number.is_integer() and abs(number) < 2**53 else number
    raise TypeError(f"{where}: {type(value).__name__} is not JSON data")


def canonical_json(value: Any, normalise: bool = True, where: str = "value") -> str:
    """The one text of a JSON value that is hashed: sorted keys, no white space; ``canonical`` numbers.

    ``normalise=False`` is the config hashes' spelling (numbers as YAML wrote them, ±inf allowed, ASCII
    escapes): the store names and the report's config hashes were made with it, and normalising would
    rename every store."""
    if not normalise:
        return json.dumps(value, sort_keys=True, separators=(",", ":"))
    return json.dumps(canonical(value, where), sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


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


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path`` (same suffix, so writers that add one do not) that replaces
    ``path`` only once written whole: a reader sees the old file or the new one, never part of one.
    A failed write (a full disk, say) leaves nothing behind and is one error naming ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise PipelineError(f"{path}: could not be written ({exc.strerror or exc})") from exc
    finally:
        tmp.unlink(missing_ok=True)


def replace_dir(src: Path, dest: Path) -> Path:
    """``dest`` becomes a copy of the folder ``src``, swapped in whole (a store entry is never half there)."""
    dest = Path(dest)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp, old = dest.with_name(f".{dest.name}.{tag}.tmp"), dest.with_name(f".{dest.name}.{tag}.old")
    try:
        shutil.copytree(src, tmp)
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
    except OSError as exc:
        if old.exists() and not dest.exists():
            os.replace(old, dest)  # the previous entry stays
        raise PipelineError(f"{dest}: could not be written ({exc.strerror or exc})") from exc
    finally:
        for leftover in (tmp, old):
            shutil.rmtree(leftover, ignore_errors=True)
    return dest


def write_text(path: Path, text: str) -> Path:
    """A table, card or summary written whole or not at all (``atomic_path``): a reader never sees half of one."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_metrics(out_dir: Path, metrics: Mapping[str, object]) -> Path:
    text = json.dumps(validate_metrics(metrics), indent=2, sort_keys=True) + "\n"
    return write_text(Path(out_dir) / METRICS_FILE, text)


def read_metrics(out_dir: Path) -> dict[str, Scalar]:
    return json.loads((Path(out_dir) / METRICS_FILE).read_text())


def write_timing(out_dir: Path, phases: Mapping[str, float]) -> Path:
    text = json.dumps({k: round(v, 4) for k, v in phases.items()}, indent=2) + "\n"
    return write_text(Path(out_dir) / TIMING_FILE, text)


def read_timing(out_dir: Path) -> dict[str, float]:
    return json.loads((Path(out_dir) / TIMING_FILE).read_text())


def deterministic_part(metrics: Mapping[str, Scalar]) -> dict[str, Scalar]:
    return {k: v for k, v in metrics.items() if not is_wall_clock(k)}


# ---------------------------------------------------------------------------------------- overrides
# Overrides travel as lists; a table cell holds them joined by spaces, an override that holds white space or a
# quote shell-quoted, so ``split_overrides(join_overrides(x)) == x`` for every list.


def join_overrides(overrides: Iterable[str]) -> str:
    return " ".join(o if o and not any(c.isspace() or c in "'\"\\" for c in o) else shlex.quote(o) for o in overrides)


def split_overrides(cell: object) -> list[str]:
    """A table cell's overrides (``join_overrides``); an empty cell (NaN from pandas included) is none. A cell
    with an unbalanced quote, as a table joined by plain spaces may hold, splits on the spaces."""
    if not isinstance(cell, str):
        return []
    try:
        return shlex.split(cell)
    except ValueError:
        return cell.split()


def override_values(overrides: Iterable[str]) -> dict[str, str]:
    """``key=value`` overrides as {key: value} (a ``+``/``~`` prefix kept in the key; a bare key maps to '')."""
    return dict(o.partition("=")[::2] for o in overrides)


def job_overrides(job_dir: Path) -> list[str]:
    """The overrides a Hydra job ran with (``OVERRIDES_FILE``); none where it was not a Hydra job."""
    import yaml

    path = Path(job_dir) / OVERRIDES_FILE
    return [str(o) for o in yaml.safe_load(path.read_text()) or []] if path.exists() else []


def sweep_rows(sweep_dir: Path) -> list[dict[str, Scalar]]:
    """One row per finished job of a multirun: job number, its overrides (``join_overrides``), its metrics."""
    rows = []
    jobs = [p for p in Path(sweep_dir).iterdir() if (p / METRICS_FILE).exists()]
    for job in sorted(jobs, key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name)):
        rows.append({"job": job.name, "overrides": join_overrides(job_overrides(job)), **read_metrics(job)})
    return rows


# ----------------------------------------------------------------------------------- adaptation log
@dataclass
class Update:
    """One pass through the regulator (Algorithm 1, steps 5–7), as logged to ``adaptation.jsonl``, MLflow and
    the ``.rrd``: the instruction, the answer, the edits kept and dropped, the gate's verdict, λ before and after."""

    t: float
    cycle: int
    instruction: str
    terrain: dict
    key: str = ""
    cached: bool = False
    calibration_key: str = ""  # llm.decode=score with llm.calibrate: the content-free scoring's key
    response: str = ""
    edits: dict[str, float] = field(default_factory=dict)
    dropped: list[tuple[str, str]] = field(default_factory=list)
    gate: dict = field(default_factory=dict)
    error: str | None = None
    before: dict[str, float] = field(default_factory=dict)
    after: dict[str, float] = field(default_factory=dict)

    @property
    def changed(self) -> dict[str, float]:
        return {k: v for k, v in self.after.items() if v != self.before[k]}

    @property
    def valid(self) -> bool:
        """A JSON object of numbers, every key in the editable set S, at least one, none outside its bounds."""
        return self.error is None and bool(self.edits) and not self.dropped and not self.gate.get("clipped")

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, line: str) -> "Update":
        doc: dict[str, Any] = json.loads(line)
        return cls(**{**doc, "dropped": [tuple(d) for d in doc.get("dropped", [])]})


def write_updates(out_dir: Path, updates: Sequence[Update]) -> Path:
    path = Path(out_dir) / ADAPTATION_FILE
    with atomic_path(path) as tmp:
        tmp.write_text("".join(json.dumps(u.as_dict(), ensure_ascii=False) + "\n" for u in updates))
    return path


def read_updates(job_dir: Path) -> list[Update]:
    """A job's regulator passes, in order; none for a job without an adaptive controller."""
    path = Path(job_dir) / ADAPTATION_FILE
    return [Update.from_json(line) for line in path.read_text().splitlines()] if path.exists() else []


def answer_counts(updates: Sequence[Update]) -> dict[str, int]:
    """Regulator passes: asked, valid (``Update.valid``), applied (λ changed), rejected by the gate, keys
    dropped, transport errors."""
    return {"asked": len(updates), "valid": sum(u.valid for u in updates),
            "applied": sum(bool(u.changed) for u in updates),
            "rejected": sum(bool(u.gate.get("rejected")) for u in updates),
            "dropped": sum(len(u.dropped) for u in updates), "errors": sum(u.error is not None for u in updates)}


def llm_keys(job_dir: Path) -> list[str]:
    """The LLM cache keys a job's regulator passes used, in call order (an unasked pass has none)."""
    return [k for u in read_updates(job_dir) for k in (u.key, u.calibration_key) if k]


def headline_keys(keys: list[str], patterns: list[str]) -> list[str]:
    """The keys matching the stage's ``headline`` patterns (fnmatch), in the patterns' order."""
    from fnmatch import fnmatchcase

    return list(dict.fromkeys(k for pattern in patterns for k in keys if fnmatchcase(k, pattern)))


def markdown_table(rows: list[dict[str, Scalar]], columns: list[str]) -> str:
    def cell(v: object) -> str:
        return f"{v:.4g}" if isinstance(v, float) else ("" if v is None else str(v))

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    return "\n".join(lines + ["| " + " | ".join(cell(row.get(c)) for c in columns) + " |" for row in rows]) + "\n"


def write_table(rows: list[dict[str, Scalar]], stem: Path, headline: Sequence[str] = ()) -> list[Path]:
    """``stem.csv`` and ``stem.md`` with the union of the rows' keys as columns: the job and its overrides,
    then the ``headline`` columns (patterns, as ``headline_keys``), then the rest in their order."""
    import csv

    keys = list(dict.fromkeys(k for row in rows for k in row))
    first = [k for k in ("job", "overrides") if k in keys] + headline_keys(keys, list(headline))
    columns = list(dict.fromkeys(first + keys))
    csv_path, md_path = stem.with_suffix(".csv"), stem.with_suffix(".md")
    with atomic_path(csv_path) as tmp, tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    write_text(md_path, markdown_table(rows, columns))
    return [csv_path, md_path]


# ------------------------------------------------------------------------------------------ ledger
# The per-episode ledger (``reports/runs.csv``): one row per episode behind a number of the report,
# with what re-runs it (section → stage, the config choices, further overrides as a JSON object) and
# the LLM cache keys it used in call order, then its metrics.json at full precision (``str`` of a
# Python float is its shortest exact spelling, so a cell compares exactly as text).
LEDGER_COLUMNS = ("section", "terrain", "controller", "llm", "llm_model", "repeat", "seed", "overrides", "llm_keys")


def ledger_cell(value: object) -> str:
    return "" if value is None else str(value)


def write_ledger(rows: list[dict[str, object]], path: Path) -> Path:
    """The ledger columns, then the union of the rows' metric keys (sorted); written atomically."""
    import csv

    metric_columns = sorted({k for row in rows for k in row} - set(LEDGER_COLUMNS))
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow([*LEDGER_COLUMNS, *metric_columns])
        writer.writerows([[ledger_cell(row.get(c)) for c in (*LEDGER_COLUMNS, *metric_columns)] for row in rows])
    os.chmod(path, 0o644)
    return path


def ledger_numbers(rows: Sequence[Mapping[str, object]], **columns: str) -> list[int]:
    """The numbers (from 1, as ``stage=verify`` names rows) of the ledger rows whose ``columns`` hold these values."""
    return [i for i, row in enumerate(rows, 1) if all(str(row.get(k)) == v for k, v in columns.items())]


def span(numbers: Sequence[int]) -> str:
    """Ledger row numbers in words: "1–210" for a run of them, "211" for one, "" for none."""
    if not numbers:
        return ""
    if list(numbers) != list(range(numbers[0], numbers[0] + len(numbers))):
        return ", ".join(map(str, numbers))
    return f"{numbers[0]}–{numbers[-1]}" if len(numbers) > 1 else str(numbers[0])


def iter_ledger(path: Path) -> Iterator[dict[str, str]]:
    """The ledger's rows as text cells, read one at a time (a long ledger costs what is taken of it); a
    file without the ledger's columns, a binary file or an oversized field is one error naming the file
    and line."""
    import csv

    try:
        with Path(path).open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            try:
                header = reader.fieldnames or []
                missing = [c for c in LEDGER_COLUMNS if c not in header]
                if header and missing:
                    raise PipelineError(f"ledger {path}: not a ledger (no column {', '.join(missing)})")
                yield from reader
            except (csv.Error, UnicodeDecodeError) as exc:
                what = "not text (a binary file?)" if isinstance(exc, UnicodeDecodeError) else exc
                raise PipelineError(f"ledger {path}, line {reader.line_num + 1}: {what}") from None
    except OSError as exc:
        raise PipelineError(f"ledger {path}: cannot be read ({exc.strerror or exc})") from exc


def read_ledger(path: Path) -> list[dict[str, str]]:
    """Every row of the ledger (``iter_ledger``)."""
    return list(iter_ledger(path))


def ledger_keys(paths: list[Path]) -> list[str]:
    """Every LLM cache key the ledgers name, in order, without repeats."""
    return list(dict.fromkeys(k for path in paths for row in read_ledger(path) for k in row["llm_keys"].split()))
