"""Where the report's numbers come from: the newest finished runs of each experiment in MLflow, and
the output folders they name (``Source``)."""

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.results import override_values, split_overrides


@dataclass(frozen=True)
class Source:
    """Where a section's numbers come from."""

    run_id: str
    config_hash: str
    directory: Path
    started: int

    @property
    def where(self) -> str:
        """The output folder, relative to the checkout when inside it (a report names no machine paths)."""
        from pipeline import WORK_ROOT

        inside = self.directory.is_relative_to(WORK_ROOT)
        return str(self.directory.relative_to(WORK_ROOT) if inside else self.directory)

    def line(self, rows: str = "") -> str:
        """Where a section's numbers come from, for a reader without this machine's MLflow database: the
        ledger rows that re-run them (``rows``, e.g. "1–36"), the config hash and the local output folder."""
        ledger = (f"ledger `runs.csv` {'rows' if '–' in rows else 'row'} {rows} (`make verify` re-runs "
                  f"{'them' if '–' in rows else 'it'}), ") if rows else ""
        return f"{ledger}config hash `{self.config_hash}`, output `{self.where}` (local, not committed)"


def latest_stage(client: Any, exp_id: str, stage: str, needs: str, llm: str | None = None,
                 not_llm: tuple[str, ...] = ()) -> Source | None:
    """The newest FINISHED run of ``stage`` whose output folder still holds ``needs``; with ``llm``, whose ``llm``
    tag (provider:model) is that; with ``not_llm``, whose tag is none of those (a run without the tag, such as
    a ``stage=all`` child's, passes)."""
    runs = client.search_runs([exp_id], filter_string=f"tags.stage = '{stage}' and attributes.status = 'FINISHED'",
                              order_by=["attributes.start_time DESC"], max_results=200)
    for r in runs:
        tag = r.data.tags.get("llm")
        if (llm and tag != llm) or tag in not_llm:
            continue
        out = Path(r.data.tags.get("hydra.output_dir", ""))
        if (out / needs).exists():
            return Source(r.info.run_id, r.data.tags.get("config_hash", "?"), out, r.info.start_time)
    return None


def control_multiruns(client: Any, exp_id: str) -> list:
    """Finished ``stage=control`` multirun parents, newest first (comparisons and λ sweeps)."""
    return client.search_runs([exp_id], filter_string="tags.kind = 'multirun' and tags.stage = 'control' and "
                                                      "attributes.status = 'FINISHED'",
                              order_by=["attributes.start_time DESC"], max_results=200)


def latest_comparison(client: Any, exp_id: str) -> Source | None:
    """The newest comparison: a ``+experiment=compare`` multirun parent or a ``stage=compare`` run."""
    parents = control_multiruns(client, exp_id)
    found = [Source(r.info.run_id, r.data.tags.get("config_hash", "?"), Path(r.data.tags["hydra.sweep_dir"]) /
                    "comparison", r.info.start_time) for r in parents
             if (Path(r.data.tags.get("hydra.sweep_dir", "")) / "comparison" / "comparison.json").exists()]
    staged = latest_stage(client, exp_id, "compare", "comparison.json")
    candidates = [s for s in [*found[:1], staged] if s is not None]
    return max(candidates, key=lambda s: s.started) if candidates else None


def _summary_overrides(sweep_dir: Path) -> list[dict[str, str]]:
    """Each job's overrides ({key: value}) from the multirun's ``summary.csv`` (``results.sweep_rows``)."""
    import csv

    summary = sweep_dir / "summary.csv"
    if not summary.exists():
        return []
    with summary.open() as f:
        return [override_values(split_overrides(row.get("overrides", ""))) for row in csv.DictReader(f)]


def latest_regulator_sweep(client: Any, exp_id: str, llm: str) -> Source | None:
    """The newest ``+experiment=regulators`` multirun whose jobs ran ``llm=<llm>`` (a config group name) on
    the class instructions alone: one whose jobs add an operator preference is the preference experiment's."""
    for r in control_multiruns(client, exp_id):
        sweep_dir = Path(r.data.tags.get("hydra.sweep_dir", ""))
        overrides = _summary_overrides(sweep_dir)
        if overrides and all(o.get("llm") == llm and "controller.guidance.preference" not in o for o in overrides):
            return Source(r.info.run_id, r.data.tags.get("config_hash", "?"), sweep_dir, r.info.start_time)
    return None


def sweeps(client: Any, exp_id: str) -> list[Source]:
    """Finished λ sweeps (multiruns over ``controller.params``), newest first."""
    found = []
    for r in control_multiruns(client, exp_id):
        sweep_dir = Path(r.data.tags.get("hydra.sweep_dir", ""))
        if any(k.lstrip("+").startswith("controller.params.") for job in _summary_overrides(sweep_dir) for k in job):
            found.append(Source(r.info.run_id, r.data.tags.get("config_hash", "?"), sweep_dir, r.info.start_time))
    return found

