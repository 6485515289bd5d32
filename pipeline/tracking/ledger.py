"""Ledger rows from job directories, and the overrides that re-run a row.

A row says what produced an episode (the stage through its section, the config group choices, the
further overrides) and what it used (the LLM cache keys, in call order), then its metrics; the
format is ``pipeline.results``' ledger. ``stage=report`` writes one row per episode behind the report;
``stage=verify`` re-runs rows from ``rerun_overrides`` and compares.
"""

import json
from pathlib import Path

import yaml

from pipeline import CONF_DIR
from pipeline.errors import InputError
from pipeline.results import llm_keys, read_metrics

SECTION_STAGE = {"comparison": "control", "sweep": "control", "generalization": "generalize", "regulators": "control",
                 "preferences": "control"}
# Overrides the ledger's own columns carry, and those that only say where things are stored, logged or served.
_COLUMN_KEYS = {"stage", "terrain", "controller", "llm", "repeat", "seed"}
_NOT_RESULTS = ("llm.cache.", "llm.server.", "tracking.", "hydra.")  # llm.server.: how a recording ran, not what


def _driver(experiment: str) -> bool:
    """An experiment that is a multirun of episodes (compare, the sweeps): the row re-runs one of its jobs."""
    path = CONF_DIR / "experiment" / f"{experiment}.yaml"
    doc = yaml.safe_load(path.read_text()) if path.exists() else {}
    return (doc or {}).get("hydra", {}).get("mode") == "MULTIRUN"


def further_overrides(task_overrides: list[str]) -> dict[str, str | None]:
    """The overrides a row needs beyond its columns: drivers, storage and logging settings left out (a
    deletion, ``~key``, is kept as ``key: null``)."""
    out: dict[str, str | None] = {}
    for override in task_overrides:
        key, has_value, value = override.partition("=")
        if key.lstrip("+~") in _COLUMN_KEYS or key.lstrip("+~").startswith(_NOT_RESULTS):
            continue
        if key.lstrip("+") == "experiment":
            kept = [e for e in value.strip("[]").split(",") if e and not _driver(e.strip())]
            if not kept:
                continue
            value = kept[0] if len(kept) == 1 else f"[{','.join(kept)}]"
        out[key] = value if has_value else None
    return out


def _hydra_dir(job_dir: Path) -> Path:
    """``.hydra`` of the job (a stage=all child's is its parent's)."""
    for d in (job_dir, job_dir.parent):
        if (d / ".hydra" / "hydra.yaml").exists():
            return d / ".hydra"
    raise InputError(f"{job_dir}: no .hydra/hydra.yaml beside the job (was it a Hydra job?)")


def episode_row(job_dir: Path, section: str) -> dict[str, object]:
    if section not in SECTION_STAGE:
        raise InputError(f"ledger section {section!r}: one of {', '.join(SECTION_STAGE)}")
    hydra = yaml.safe_load((_hydra_dir(job_dir) / "hydra.yaml").read_text())["hydra"]
    choices, metrics = hydra["runtime"]["choices"], read_metrics(job_dir)
    return {"section": section,
            "terrain": metrics["terrain"] if section == "generalization" else choices["terrain"],
            "controller": choices["controller"], "llm": choices["llm"], "llm_model": metrics.get("llm_model", ""),
            "repeat": metrics["repeat"], "seed": metrics["seed"],
            "overrides": json.dumps(further_overrides(list(hydra["overrides"]["task"])), sort_keys=True),
            "llm_keys": " ".join(llm_keys(job_dir)), **metrics}


def rerun_overrides(row: dict[str, str], number: int | None = None) -> list[str]:
    """The overrides of one job that re-runs ``row`` (ledger row ``number``, named in an error)."""
    where = f"ledger row {number}" if number is not None else "a ledger row"
    stage = SECTION_STAGE.get(row.get("section", ""))
    if stage is None:
        raise InputError(f"{where}: section {str(row.get('section'))[:40]!r} is not one of {', '.join(SECTION_STAGE)}")
    try:
        further = json.loads(row["overrides"])
        if not isinstance(further, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        raise InputError(f"{where}: its overrides cell is not a JSON object ({exc})"[:300]) from None
    out = [f"stage={stage}", f"controller={row['controller']}", f"llm={row['llm']}", f"seed={row['seed']}",
           f"repeat={row['repeat']}"]
    if stage == "control":
        out.append(f"terrain={row['terrain']}")
    return out + [k if v is None else f"{k}={v}" for k, v in further.items()]
