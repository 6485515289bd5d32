"""MLflow runs for Hydra jobs.

The embedded default is a SQLite database at ``.mlflow/mlflow.db`` in the repository with artifacts
under ``.mlflow/artifacts`` (MLflow 3.18 refuses plain file stores). ``tracking.mlflow.uri`` points
at a team's server instead. Everything goes through ``MlflowClient`` with explicit run ids, so
several runs (a stage=all parent and its stage children) can be open in one process.
"""

import functools
import logging
import os
import socket
import subprocess
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pipeline import timing
from pipeline.errors import InputError, first_line, redact
from pipeline.results import Scalar, write_text
from pipeline.tracking.content import content_hash

log = logging.getLogger(__name__)

PARENT_RUN_FILE = "mlflow_parent_run_id"
_BATCH = 100  # MLflow caps params per log_batch call at 100; metrics at 1000


def _sqlite_path(uri: str) -> Path | None:
    return Path(uri.removeprefix("sqlite:///")).resolve() if uri.startswith("sqlite:///") else None


@dataclass(frozen=True)
class TrackingSpec:
    """``tracking.mlflow``: the store (``uri``, else a SQLite database in ``local_dir``; a SQLite path made
    absolute) and the experiment every run goes into."""

    uri: str
    experiment: str

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "TrackingSpec":
        m = cfg["tracking"]["mlflow"]
        uri = str(m["uri"]) if m["uri"] else f"sqlite:///{Path(m['local_dir']) / 'mlflow.db'}"
        db = _sqlite_path(uri)
        return cls(f"sqlite:///{db}" if db is not None else uri, str(m["experiment"]))


@dataclass(frozen=True)
class JobRecord:
    """What a job's run is named, tagged and given as params, taken from its config once: the name
    (``stage.run_name``), the plain tags to filter by and the config hash, and the params of the groups it reads."""

    name: str
    tags: dict[str, str]
    params: dict[str, Any]

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "JobRecord":
        return cls(str(cfg["stage"]["run_name"]), {"config_hash": config_hash(cfg), **_stage_tags(cfg)},
                   _tracked_params(cfg))


# A tracking server that does not answer fails a job in seconds, not minutes (MLflow's own defaults:
# 120 s a request, 7 retries with backoff); the environment may still set other values.
HTTP_LIMITS = {"MLFLOW_HTTP_REQUEST_TIMEOUT": "10", "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1",
               "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1"}

# MLflow's UI opens an experiment of this kind on its runs table (training), not as GenAI evaluations.
EXPERIMENT_KIND, ML_EXPERIMENT = "mlflow.experimentKind", "custom_model_development"


@functools.cache
def _client_for(uri: str):
    """One client per process and store. A new SQLite database gets its schema under a file lock beside it:
    two processes migrating one database at once leave it half-made for good ("table _alembic_tmp_… already
    exists")."""
    for name, value in HTTP_LIMITS.items():
        os.environ.setdefault(name, value)
    # Imported here: `import mlflow` costs seconds and only jobs that log need it.
    from filelock import FileLock
    from mlflow.tracking import MlflowClient

    logging.getLogger("mlflow").setLevel(logging.WARNING)  # its INFO lines (schema creation) on stderr are noise
    db = _sqlite_path(uri)
    if db is None:
        return MlflowClient(tracking_uri=uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(db.with_name(db.name + ".lock")):
        return MlflowClient(tracking_uri=uri)  # opens the store: creates or upgrades the schema


def ensure_experiment(spec: TrackingSpec) -> tuple[Any, str]:
    """Create the database (schema) and the experiment once; return (client, experiment id). A store that
    cannot be reached is one ``InputError`` naming the URI."""
    name, uri = spec.experiment, spec.uri
    try:
        client = _client_for(uri)
        exp = client.get_experiment_by_name(name)
    except Exception as exc:
        raise InputError(f"tracking.mlflow.uri={uri}: the tracking store does not answer "
                         f"({type(exc).__name__}: {first_line(exc)})") from None
    if exp is not None:
        if EXPERIMENT_KIND not in exp.tags:  # one made before the kind was set
            client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND, ML_EXPERIMENT)
        return client, exp.experiment_id
    # A SQLite store keeps artifacts beside the database; a server decides for itself.
    db = _sqlite_path(uri)
    artifact_location = (db.parent / "artifacts").as_uri() if db is not None else None
    try:
        return client, client.create_experiment(name, artifact_location=artifact_location,
                                                tags={EXPERIMENT_KIND: ML_EXPERIMENT})
    except Exception:  # another process created it between our lookup and create
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return client, exp.experiment_id


def config_hash(cfg: DictConfig) -> str:
    """What produced a number: the whole config without the hydra node, by ``content_hash`` (storage
    locations, worker and thread counts left out, paths relative to the checkout)."""
    return content_hash(cfg, [k for k in cfg if k != "hydra"])


def _resolved_without_hydra(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as plain containers, minus the ``hydra`` node (present in callbacks)."""
    return {k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k]) else cfg[k]
            for k in cfg if k != "hydra"}


@functools.cache
def git_state() -> dict[str, str]:
    """The commit the running code came from and whether its tree differed from it (MLflow's own tag name
    for the commit, so its UI shows it), and the package version; "unknown" for an installed wheel."""
    from importlib.metadata import PackageNotFoundError, version

    import pipeline

    root = Path(pipeline.__file__).resolve().parents[1]
    try:
        package = {"code_version": version("lgnmpc-pipeline")}
    except PackageNotFoundError:
        package = {"code_version": "unknown"}

    def git(*args: str) -> str | None:
        if not (root / ".git").exists():  # a wheel in site-packages: not whatever repository holds it
            return None
        try:
            done = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"mlflow.source.git.commit": "unknown", "git_dirty": "unknown", **package}
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return {"mlflow.source.git.commit": commit.strip(), "git_dirty": str(bool(dirty and dirty.strip())).lower(),
            **package}


def source_tags(stage: str | None) -> dict[str, str]:
    """What ran, in the tags MLflow's UI shows as a run's source and entry point: the console script (a
    local run) and the stage where the run is one's, with the commit and its package version (``git_state``)."""
    entry = {"mlflow.project.entryPoint": f"stage={stage}"} if stage else {}
    return {"mlflow.source.name": "lgnmpc", "mlflow.source.type": "LOCAL", **entry, **git_state()}


def _tracked_groups(cfg: DictConfig) -> list[str]:
    """The config groups a job reads: ``stage.tracked_groups``, with ``controller.tracked_groups`` when the
    stage runs a controller (the adaptive NMPC reads model, llm and adapt; the geometric one none)."""
    groups = list(OmegaConf.select(cfg, "stage.tracked_groups", default=[]) or [])
    if "controller" in groups:
        groups += list(OmegaConf.select(cfg, "controller.tracked_groups", default=[]) or [])
    return groups


def _stage_tags(cfg: DictConfig) -> dict[str, str]:
    """Plain tags to filter runs by: the stage, and the controller, terrain and LLM where the stage uses them."""
    groups = set(_tracked_groups(cfg))
    tags = {"stage": str(cfg["stage"]["name"]), "seed": str(cfg["seed"])}
    if "controller" in groups:
        tags["controller"] = str(cfg["controller"]["name"])
    if "terrain" in groups:
        tags["terrain"] = str(cfg["terrain"]["name"])
    if "llm" in groups:
        tags["llm"] = f"{cfg['llm']['provider']}:{cfg['llm']['model']}"
    return tags


def _tracked_params(cfg: DictConfig) -> dict[str, str]:
    """The top-level scalars and the config groups the job reads (``tracked_groups``), flattened."""
    groups = _tracked_groups(cfg)
    resolved = _resolved_without_hydra(cfg)
    picked = {k: v for k, v in resolved.items() if k in groups or not isinstance(v, Mapping)}
    return _flatten(picked)


def _flatten(node: Any, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    if isinstance(node, Mapping):
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = str(node)[:6000]
    return out


class MlflowRun:
    """One MLflow run, addressed by id. Stages log through this object, never through globals."""

    def __init__(self, client: Any, experiment_id: str, run_id: str):
        self.client, self.experiment_id, self.run_id = client, experiment_id, run_id

    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(k, str(v)) for k, v in params.items()]
        for i in range(0, len(items), _BATCH):
            self.client.log_batch(self.run_id, params=items[i : i + _BATCH])

    def log_metrics(self, metrics: Mapping[str, Scalar], step: int = 0) -> None:
        """Numbers and booleans become metrics (one batched call); strings become tags."""
        from mlflow.entities import Metric, RunTag

        ts = int(time.time() * 1000)
        nums = [Metric(k, float(v), ts, step) for k, v in metrics.items() if not isinstance(v, str)]
        tags = [RunTag(f"metric.{k}", v) for k, v in metrics.items() if isinstance(v, str)]
        for i in range(0, len(nums), 1000):
            self.client.log_batch(self.run_id, metrics=nums[i : i + 1000])
        if tags:
            self.client.log_batch(self.run_id, tags=tags)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    @contextmanager
    def child(self, name: str, tags: Mapping[str, str] | None = None) -> Iterator["MlflowRun"]:
        with open_run(self.client, self.experiment_id, name, parent_run_id=self.run_id, tags=tags) as run:
            yield run


def _owner() -> dict[str, str]:
    """Who holds a run while it is RUNNING: this host and process (``mark_stale_runs`` reads them)."""
    return {"host": socket.gethostname(), "pid": str(os.getpid())}


def _run_tags(name: str, tags: Mapping[str, str]) -> dict[str, str]:
    """Every run's tags: its name, its source (with the entry point of the stage it is tagged with), its
    owner, then its own."""
    return {"mlflow.runName": name, **source_tags(tags.get("stage")), **_owner(), **tags}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def mark_stale_runs(client: Any, experiment_id: str) -> list[str]:
    """Runs left RUNNING by a process of this host that no longer exists (SIGKILL, a crash, a killed
    worker) end KILLED, with a note; runs of other hosts and of live processes are left alone."""
    host, stale = socket.gethostname(), []
    for r in client.search_runs([experiment_id], filter_string="attributes.status = 'RUNNING'", max_results=1000):
        pid = r.data.tags.get("pid", "")
        if r.data.tags.get("host") == host and pid.isdigit() and not _alive(int(pid)):
            client.set_tag(r.info.run_id, "killed_note", f"found RUNNING with its process {pid} on {host} gone "
                                                         "(SIGKILL, a crash or a killed worker): ended KILLED")
            client.set_terminated(r.info.run_id, status="KILLED")
            stale.append(r.info.run_id)
    return stale


@contextmanager
def open_run(client: Any, experiment_id: str, name: str, parent_run_id: str | None = None,
             tags: Mapping[str, str] | None = None) -> Iterator[MlflowRun]:
    """A run that always ends: FINISHED on success, KILLED on Ctrl-C/SIGTERM, FAILED otherwise."""
    all_tags = _run_tags(name, tags or {})
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    run = client.create_run(experiment_id, tags=all_tags, run_name=name)
    handle = MlflowRun(client, experiment_id, run.info.run_id)
    try:
        yield handle
    except KeyboardInterrupt:
        client.set_terminated(handle.run_id, status="KILLED")
        raise
    except BaseException as exc:
        client.set_tag(handle.run_id, "error", redact(f"{type(exc).__name__}: {exc}")[:5000])
        client.set_terminated(handle.run_id, status="FAILED")
        raise
    client.set_terminated(handle.run_id, status="FINISHED")


def parent_run_id_for(sweep_dir: Path) -> str | None:
    f = Path(sweep_dir) / PARENT_RUN_FILE
    return f.read_text().strip() if f.exists() else None


@contextmanager
def job_run(spec: TrackingSpec, job: JobRecord, out_dir: Path, sweep_dir: Path | None) -> Iterator[MlflowRun]:
    """The run of one Hydra job: a child of the multirun's parent when there is one.

    Named by ``stage.run_name`` (``control/nmpc_adaptive/stairs_up/s0-r1``), then `` #<job number>`` in a
    multirun (the job's folder, so a sweep's trials differ by name too) or `` @<start time>`` for a single
    job (the same command run twice gives two names); logs the groups the stage uses as params and the
    composed config and overrides as artifacts; tags the stage, controller, terrain, LLM, source, git
    commit, output dir and config hash.
    """
    started = time.perf_counter()
    client, exp_id = ensure_experiment(spec)
    for run_id in mark_stale_runs(client, exp_id):
        log.warning("MLflow run %s was left RUNNING by a process that is gone: marked KILLED", run_id)
    parent = parent_run_id_for(sweep_dir) if sweep_dir is not None else None
    tags = {"hydra.output_dir": str(out_dir), **job.tags}
    name = job.name + (f" #{out_dir.name}" if sweep_dir is not None else time.strftime(" @%H:%M:%S"))
    with open_run(client, exp_id, name, parent_run_id=parent, tags=tags) as run:
        run.log_params(job.params)
        for f in ("config.yaml", "overrides.yaml", "hydra.yaml"):
            p = out_dir / ".hydra" / f
            if p.exists():
                run.log_artifact(p, "hydra")
        timing.add("tracking", time.perf_counter() - started)
        yield run
        ending = time.perf_counter()
    timing.add("finish", time.perf_counter() - ending)


def start_parent_run(spec: TrackingSpec, sweep: JobRecord, sweep_dir: Path) -> str:
    """Create the DB, experiment and the multirun's parent run before any worker starts, named and tagged as
    ``sweep`` says (with ``kind=multirun``, the sweep folder, the commit and the owner) and its params (the
    sweep's definition) logged; its id goes into the sweep folder for the workers."""
    client, exp_id = ensure_experiment(spec)
    tags = _run_tags(sweep.name, {"kind": "multirun", "hydra.sweep_dir": str(sweep_dir), **sweep.tags})
    run = client.create_run(exp_id, tags=tags, run_name=sweep.name)
    MlflowRun(client, exp_id, run.info.run_id).log_params(sweep.params)
    write_text(sweep_dir / PARENT_RUN_FILE, run.info.run_id)  # a worker reads a whole id or none
    log.info("MLflow parent run %s (%s)", run.info.run_id, spec.uri)
    return run.info.run_id


def log_artifacts(spec: TrackingSpec, run_id: str, paths: list[Path]) -> None:
    client = _client_for(spec.uri)
    for path in paths:
        client.log_artifact(run_id, str(path))


def end_parent_run(spec: TrackingSpec, run_id: str) -> None:
    """End the multirun's parent (a no-op for one already ended): children still RUNNING here lost their
    worker (an interrupt, or a failed job that stopped the others) and end KILLED; then the parent is
    FINISHED when every child finished, FAILED when one failed (or none started), else KILLED."""
    client = _client_for(spec.uri)
    if client.get_run(run_id).info.status != "RUNNING":
        return
    children = client.search_runs([client.get_run(run_id).info.experiment_id],
                                  filter_string=f"tags.mlflow.parentRunId = '{run_id}'")
    for child in children:
        if child.info.status == "RUNNING":
            client.set_tag(child.info.run_id, "killed_note", "its worker was stopped before the job ended")
            client.set_terminated(child.info.run_id, status="KILLED")
    statuses = {c.info.status for c in children}
    status = ("FINISHED" if children and statuses == {"FINISHED"}
              else "FAILED" if not children or "FAILED" in statuses else "KILLED")
    client.set_terminated(run_id, status=status)
