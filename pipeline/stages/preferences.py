"""Stage ``preferences``: does an answerer follow the operator's words in the closed loop?

``+experiment=preferences`` runs the adaptive NMPC on the comparison's terrains and paired repeats under two
opposite operator preferences (``controller.guidance.preferences``: hurry, fragile), added to every class
instruction, for each answerer: the rule table and the fine-tuned SmolLM2 (``llm=smollm2_ft``) in the choices
task, and the freeze-only controller, which asks no one and so cannot follow any word. This stage reads every
multirun under ``preferences.root`` and writes ``preferences.json``: per answerer the paired contrasts of time
to goal, shock and the physical aggregate between the two preferences (``metrics.comparison.preference_contrasts``)
and every episode's numbers; the answers those episodes used that the committed records (``llm.cache.records``)
lack are exported there. ``make preferences`` runs it all and copies the result into ``reports/``; the report's
ledger holds every episode as a "preferences" row (``preference_jobs``), which ``make verify`` re-runs.
"""

import json
from pathlib import Path

import pandas as pd
from omegaconf import DictConfig

from pipeline.adapt.cache import LlmCache
from pipeline.errors import InputError
from pipeline.metrics.comparison import CONTRASTS, preference_contrasts
from pipeline.metrics.penalties import INDICATORS, finite_or_none
from pipeline.results import Scalar, job_overrides, llm_keys, sweep_rows, write_text
from pipeline.stages.compare import compare_config
from pipeline.tracking.mlflow import MlflowRun

PREFERENCE = "controller.guidance.preference"


def preference_runs(root: Path) -> pd.DataFrame:
    """One row per finished episode of the multiruns under ``root``: answerer, preference, terrain, repeat and
    the indicators (the answerer: ``freeze_only`` for the controller that asks no one, else the ``llm``)."""
    rows = []
    for sweep in sorted(p for p in Path(root).glob("*") if p.is_dir()):
        for row in sweep_rows(sweep):
            overrides = dict(o.split("=", 1) for o in job_overrides(sweep / str(row["job"])) if "=" in o)
            if PREFERENCE not in overrides:
                continue
            answerer = "freeze_only" if row.get("controller") == "nmpc_freeze_only" else overrides.get("llm", "rules")
            rows.append({**row, "answerer": answerer, "preference": overrides[PREFERENCE],
                         "job_dir": str(sweep / str(row["job"]))})
    if not rows:
        raise InputError(f"preferences.root={root}: no finished +experiment=preferences episodes "
                         "(run make preferences)")
    return pd.DataFrame(rows)


def preference_jobs(root: Path) -> list[Path]:
    """The episodes' job folders, in the order of ``preference_runs`` (the ledger's "preferences" rows);
    none where the experiment has not run (no ``root``)."""
    return [Path(job) for job in preference_runs(root).job_dir] if Path(root).is_dir() else []


def commit_records(cfg: DictConfig, runs: pd.DataFrame) -> int:
    """The answers the episodes used that the committed records (``llm.cache.records``) lack, exported there
    from the local cache (a recording run's); the number written."""
    keys = {k for job in runs.job_dir for k in llm_keys(Path(job))}
    records = Path(cfg.llm.cache.records)
    missing = sorted(k for k in keys if not (records / f"{k}.json").exists())
    if missing:
        with LlmCache(Path(cfg.llm.cache.dir), "replay", records) as cache:
            cache.export(keys=missing)
    return len(missing)


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    runs = preference_runs(Path(cfg.preferences.root))
    exported = commit_records(cfg, runs)
    compare = compare_config(cfg)
    contrasts = preference_contrasts(runs, compare["scales"], int(compare["bootstrap"]["resamples"]), int(cfg.seed),
                                     *cfg.preferences.contrast)
    columns = ["answerer", "preference", "terrain", "repeat", "success", "time_to_goal_s", *INDICATORS]
    ordered = runs[columns].sort_values(["answerer", "preference", "terrain", "repeat"])
    plain = [{k: v.item() if hasattr(v, "item") else v for k, v in row.items()} for row in ordered.to_dict("records")]
    episodes = [{k: finite_or_none(v) if isinstance(v, float) else v for k, v in row.items()} for row in plain]
    doc = {"contrast": list(cfg.preferences.contrast), "preferences": dict(cfg.controller.guidance.preferences),
           "interval": f"90 % percentile bootstrap over (terrain, repeat) pairs, terrains as strata "
                       f"({compare['bootstrap']['resamples']} resamples)", "answerers": contrasts,
           "episodes": episodes}
    write_text(out_dir / "preferences.json", json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n")
    run.log_artifact(out_dir / "preferences.json")
    metrics: dict[str, Scalar] = {"episodes": len(runs), "records_exported": exported}
    for answerer, c in contrasts.items():
        metrics[f"{answerer}.follows"] = c["follows"]
        metrics |= {f"{answerer}.{k}": c[k]["mean"] for k in CONTRASTS if c[k]["mean"] is not None}
    return metrics
