"""Stage ``report``: ``reports/`` from the latest finished experiments (found through MLflow).

``python -m pipeline stage=report`` (``make report`` runs every experiment first)
→ ``reports/report.md``, ``reports/report.html``, ``reports/figures/``, ``reports/comparison.json``,
the ledger ``reports/runs.csv`` (one row per episode behind a number, what ``stage=verify`` re-runs)
and, in ``report.llm_records`` (``cache/llm/``), exactly the LLM cache records those episodes used.
Sections: the comparison (Table II, Sec. V-D), generalisation (Fig. 7), the loss ablation (Figs. 4–5),
the PPO baseline's training, the real-log IMU analysis (Fig. 8); a missing experiment is named with
the command that produces it. A store that gives fewer ledger rows in a section than the ledger already
in ``report.dir`` holds is refused before anything is written or pruned (``report.force=true`` overrides).
"""

import datetime as dt
from collections import Counter
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from pipeline import CONF_DIR
from pipeline.adapt.cache import LlmCache, prune
from pipeline.errors import InputError
from pipeline.kinematics.dataset import DataSpec
from pipeline.report import sections as report_sections
from pipeline.report.page import Section, write
from pipeline.report.sections import PaperClaims
from pipeline.results import Scalar, iter_ledger, ledger_numbers, read_metrics, span, sweep_rows, write_ledger
from pipeline.stages.compare import compare_config
from pipeline.stages.preferences import preference_jobs
from pipeline.tracking.discovery import Source, latest_comparison, latest_regulator_sweep, latest_stage, sweeps
from pipeline.tracking.ledger import episode_row
from pipeline.tracking.mlflow import MlflowRun, TrackingSpec, ensure_experiment, git_state


def comparison_jobs(src: Source) -> list[Path]:
    """The job folders behind a comparison (a compare multirun's, or those a stage=compare re-tabulated)."""
    import pandas as pd

    staged = src.directory / "metrics.json"
    root = Path(read_metrics(src.directory)["sweep_dir"]) if staged.exists() else src.directory.parent
    return [root / str(job) for job in pd.read_csv(src.directory / "runs.csv")["job"]]


def ledger_rows(sources: dict[str, Source | None], found_sweeps: list[Source], regulators: dict[str, Source | None],
                courses: dict[str, Source | None], preferences: list[Path]) -> list[dict]:
    """One row per episode behind the report: the comparison's, the generalisation course's, each terrain's
    best sweep trial, then every other regulator's episodes and courses (``regulators``, ``courses``), then
    the preference experiment's episodes (``preferences``, their job folders)."""
    rows = [episode_row(job, "comparison") for job in comparison_jobs(sources["compare"])] if sources["compare"] \
        else []
    if sources["generalize"] is not None:
        rows.append(episode_row(sources["generalize"].directory, "generalization"))
    best = report_sections.best_trials(found_sweeps)
    rows += [episode_row(src.directory / str(trial.job), "sweep") for src, _, trial in best]
    for src in regulators.values():
        if src is not None:
            rows += [episode_row(src.directory / str(job), "regulators") for job in sweep_jobs(src.directory)]
    rows += [episode_row(src.directory, "generalization") for src in courses.values() if src is not None]
    return rows + [episode_row(job, "preferences") for job in preferences]


def sweep_jobs(sweep_dir: Path) -> list[str]:
    """A multirun's finished jobs, in job order."""
    return [str(row["job"]) for row in sweep_rows(sweep_dir)]


def llm_tag(group: str) -> str:
    """The ``llm`` tag (provider:model) of the runs of an ``llm`` config group."""
    llm = OmegaConf.load(CONF_DIR / "llm" / f"{group}.yaml")
    return f"{llm.provider}:{llm.model}"


def commit_records(cfg: DictConfig, rows: list[dict]) -> tuple[int, int]:
    """Export exactly the cache entries the ledger's episodes used into ``report.llm_records`` and delete
    every other record there: the committed cache is what the report needs. (exported, pruned)"""
    keys = [k for row in rows for k in str(row["llm_keys"]).split()]
    records = Path(cfg.report.llm_records)
    with LlmCache(Path(cfg.llm.cache.dir), "record", Path(cfg.llm.cache.records)) as cache:
        written = cache.export(keys=keys, into=records)
    return len(written), len(prune(records, set(keys), force=bool(cfg.report.force)))


def regulator_words(rows: list[dict]) -> str:
    """Who answered the adaptive episodes' prompts, in plain words (from the ledger)."""
    named = sorted({(str(r["llm"]), str(r["llm_model"])) for r in rows if r["llm_model"]})
    if not named:
        return "no adaptive episode in this report"
    return "; ".join(f"`llm={group}` — a deterministic rule table (`conf/llm/rules.yaml`, model id `{model}`), "
                     "not a language model" if group == "rules" else f"`llm={group}`, the model `{model}`"
                     for group, model in named)


def held_out_geometry(cfg: DictConfig) -> dict[str, dict[str, float]]:
    """PPO's held-out geometry, {terrain: {height | riser | tread: m}}."""
    return {t: {k: float(g[k]) for k in ("height", "riser", "tread") if g.get(k) is not None}
            for t, g in cfg.ppo.held_out.items()}


def trained_heights(cfg: DictConfig) -> dict[str, tuple[float, float]]:
    """The step heights the kinematics data saw (block height, stair riser), as (low, high) by terrain."""
    return {f"{name} {key}": (lo, hi) for name, dims in DataSpec.from_config(cfg).terrain_ranges.items()
            for key, (lo, hi) in dims.items() if key in ("height", "riser")}


def _commit() -> str:
    state = git_state()
    commit = state["mlflow.source.git.commit"]
    return commit[:7] + (" with uncommitted changes" if state["git_dirty"] == "true" else "")


def shrinkage(rows: list[dict], ledger: Path, sources: dict[str, Source | None]) -> str | None:
    """Why this report would hold less than the one at ``ledger`` (None: it would not): per section,
    the committed rows against the rows found, and the experiments the store lacks. A report written
    from a store without the experiments' runs would otherwise replace the committed one, and the
    records, figures and JSON files it names, with nothing."""
    if not ledger.exists():
        return None
    before = Counter(r["section"] for r in iter_ledger(ledger))
    after = Counter(str(r["section"]) for r in rows)
    fewer = [f"{section} {n} → {after[section]}" for section, n in before.items() if after[section] < n]
    if not fewer:
        return None
    missing = [name for name, src in sources.items() if src is None]
    return (f"report: this tracking store gives fewer ledger rows than {ledger} holds ({', '.join(fewer)}; "
            f"experiments not found: {', '.join(missing) or 'none'}); nothing was written or pruned. Point "
            "tracking.mlflow.uri at the store that ran them, or pass report.force=true to replace it anyway")


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    client, exp_id = ensure_experiment(TrackingSpec.from_config(cfg))
    others = list(cfg.report.regulators)
    sources = {"compare": latest_comparison(client, exp_id),  # the course under the comparison's regulator:
               "generalize": latest_stage(client, exp_id, "generalize", "per_height.json",  # no other's
                                          not_llm=tuple(llm_tag(name) for name in others)),
               "ablation": latest_stage(client, exp_id, "ablation", "ablation.json"),
               "train_ppo": latest_stage(client, exp_id, "train_ppo", "evaluation.json"),
               "imu": latest_stage(client, exp_id, "imu", "metrics.json")}
    paper = PaperClaims.from_config(cfg.report.paper)
    found_sweeps = sweeps(client, exp_id)
    found_regulators = {name: latest_regulator_sweep(client, exp_id, name) for name in others}
    courses = {name: latest_stage(client, exp_id, "generalize", "per_height.json", llm_tag(name)) for name in others}
    rows = ledger_rows(sources, found_sweeps, found_regulators, courses, preference_jobs(Path(cfg.preferences.root)))
    report_dir = Path(cfg.report.dir)
    if not cfg.report.force and (why := shrinkage(rows, report_dir / "runs.csv", sources)):
        raise InputError(why)
    exported, pruned = commit_records(cfg, rows)  # first: the regulators section reads the records
    # the comparison's regulator: neither the others beside it nor the preference experiment's answerers
    regulator = regulator_words([r for r in rows if r["llm"] not in others and r["section"] != "preferences"])
    compare_section, summary = report_sections.comparison(sources["compare"], paper, regulator,
                                                          span(ledger_numbers(rows, section="comparison")))
    generalize_row = next(iter(ledger_numbers(rows, section="generalization")), 0)  # the comparison regulator's
    ablation_section, ablation = report_sections.ablation(sources["ablation"], paper, Path(cfg.report.loss_search))
    sections = [compare_section, report_sections.tuning(Path(cfg.report.tuning)),
                report_sections.sensitivity(Path(cfg.report.sensitivity)),
                report_sections.sweep(found_sweeps, sources["compare"], ledger_numbers(rows, section="sweep"),
                                      regulator),
                report_sections.generalization(sources["generalize"], paper, generalize_row, regulator,
                                               trained_heights(cfg)),
                ablation_section,
                report_sections.ppo(sources["train_ppo"], len(cfg.ppo.terrains), held_out_geometry(cfg), paper),
                report_sections.imu(sources["imu"]),
                report_sections.regulators(sources["compare"], found_regulators,
                                           {"rules": sources["generalize"], **courses}, compare_config(cfg),
                                           int(cfg.seed),
                                           {n: span(ledger_numbers(rows, section="regulators", llm=n)) for n in others},
                                           Path(cfg.report.llm_records),
                                           Path(cfg.report.bench_llm)),
                report_sections.llm_eval(Path(cfg.report.llm_eval)),
                report_sections.preferences(Path(cfg.report.preferences))]
    now = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    intro = Section("About this report")
    intro.text(f"Generated {now} from commit `{_commit()}` by `python -m pipeline stage=report` "
               f"(`make report` reruns every experiment first). Simulation: PyBullet. Every number of the "
               f"language-guided controller comes from {regulator}, through the replayable cache"
               + (f", except in “Regulators side by side”, which sets {', '.join(f'`llm={n}`' for n in others)} beside "
                  "it" if any(found_regulators.values()) else "") + ". Each episode "
               "behind a number is a row of the ledger `runs.csv` (`make verify` re-runs them).")
    report_dir.mkdir(parents=True, exist_ok=True)
    extra = {name: body for name, body in (("comparison.json", summary), ("ablation.json", ablation)) if body}
    for name in {"comparison.json", "ablation.json"} - set(extra):
        (report_dir / name).unlink(missing_ok=True)  # never leave an older result behind
    paths = write(report_dir, "Language-guided terrain-adaptive neural MPC — reproduction report", [intro, *sections],
                  extra)
    ledger = write_ledger(rows, report_dir / "runs.csv")
    for path in [*paths[:3], ledger]:
        run.log_artifact(path)
    metrics: dict[str, Scalar] = {"report_dir": str(report_dir), "figures": sum(p.suffix == ".png" for p in paths),
                                  "ledger_rows": len(rows), "llm_records": exported, "llm_records_pruned": pruned}
    metrics |= {f"source.{k}": v.run_id if v else "missing" for k, v in sources.items()}
    metrics |= {f"aggregate.{k}": v for k, v in summary.get("aggregate", {}).items()}
    return metrics
