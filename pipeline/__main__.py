"""``lgnmpc stage=<name> [overrides]`` (= ``python -m pipeline …``) — the single entry point.

With no arguments it prints the short help (stages, examples, where outputs go): a bare command never
starts a long job.

Errors in the input (config, overrides, files) end in one line naming the cause, on stderr, exit 2;
the full traceback is in the job's log file, or on screen with ``HYDRA_FULL_ERROR=1``. Ctrl-C ends
in one line (exit 130), SIGTERM too (exit 143); either way the run is marked KILLED. An override
shaped like an API key is refused before anything is written (keys come from the environment only).
"""

import ast
import os
import signal
import string
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from pipeline import CONF_DIR, timing
from pipeline.errors import SECRET, PipelineError, Terminated, one_line, redact

_FAILED: list[Exception] = []  # a single run's failure, raised again once Hydra has returned


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> float | None:
    """Returns the metric named by ``objective`` (what a sweeper such as Optuna minimises), if any.

    A single run's exception is kept for ``main`` instead of raised through Hydra, which would first
    print its own "Error executing job" line; a multirun job's goes through Hydra to the sweeper."""
    single = HydraConfig.get().mode == RunMode.RUN
    timing.start_job(single)
    with timing.phase("imports"):
        from pipeline.app import run_job  # after composition: a bad override fails before heavy imports

    try:
        metrics = run_job(cfg)
    except Exception as exc:
        if not single:
            raise
        _FAILED.append(exc)
        return None
    return float(metrics[cfg.objective]) if cfg.get("objective") else None


class _FailedJobLine:
    """stderr, less the line Hydra writes before re-raising a multirun job's exception ("Error executing
    job with overrides: […]"): the job's overrides go into our one error line instead."""

    PREFIX = "Error executing job with overrides: "

    def __init__(self, stream) -> None:
        self.stream, self.overrides = stream, None

    def write(self, text: str) -> int:
        if text.startswith(self.PREFIX):
            from pipeline.results import join_overrides  # numpy's import: only on a failed job

            listed = text[len(self.PREFIX):].strip()
            try:
                self.overrides = join_overrides(ast.literal_eval(listed))
            except (ValueError, SyntaxError):
                self.overrides = listed
            return len(text)
        return self.stream.write(text)

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def _terminate(*_: object) -> None:
    raise Terminated()


def short_help() -> str:
    """What ``--help`` prints (``conf/hydra/help/lgnmpc.yaml``), without composing a config: Hydra's plugin
    scan alone takes longer than a help should."""
    import yaml

    doc = yaml.safe_load((CONF_DIR / "hydra" / "help" / "lgnmpc.yaml").read_text())
    groups = "\n".join(f"{d.name}: {', '.join(sorted(f.stem for f in d.glob('*.yaml')))}"
                       for d in sorted(CONF_DIR.iterdir()) if d.is_dir() and d.name != "hydra")
    return string.Template(f"{doc['header']}\n{doc['footer']}").substitute(APP_CONFIG_GROUPS=groups)


# Launchers that come with an extra of this package: the plugin's name in Hydra's error → the extra.
LAUNCHER_EXTRAS = {"ray": "ray", "RayLauncher": "ray", "submitit": "slurm", "slurm": "slurm"}


def install_hint(message: str) -> str:
    """How to get a launcher Hydra could not find (its plugin is an optional extra)."""
    if "hydra/launcher" not in message and "Launcher" not in message:
        return ""
    extra = next((e for name, e in LAUNCHER_EXTRAS.items() if name in message), None)
    return f" (this launcher's plugin is an extra: pip install -e '.[{extra}]')" if extra else ""


# Overrides through which a config could set ``hydra.mode`` (the experiments do: a multirun without -m).
MODE_SETTERS = ("experiment", "hydra.mode")


def compose_once(args: list[str]) -> None:
    """Hydra composes the whole config twice per launch, once only to read ``hydra.mode``. When no override
    can set it (no experiment, no ``hydra.mode``, no flag but -m), the mode is the command's own: RUN, or
    MULTIRUN with -m."""
    if any(a.lstrip("+~").startswith(MODE_SETTERS) or (a.startswith("-") and a not in ("-m", "--multirun"))
           for a in args):
        return
    from hydra._internal.hydra import Hydra

    Hydra.get_mode = lambda self, config_name, overrides: None


def main() -> None:
    timing.main_started()
    if len(sys.argv) == 1:
        print(short_help(), end="")
        return
    compose_once(sys.argv[1:])
    show_traceback = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"  # let exceptions reach us instead of Hydra's multi-line report
    signal.signal(signal.SIGTERM, _terminate)  # end runs KILLED, not FAILED or RUNNING
    if found := next((arg for arg in sys.argv[1:] if SECRET.search(arg)), None):
        print(f"error: the override of {found.partition('=')[0]} holds something shaped like an API key or a URL's "
              "user:password (not echoed, nothing written); credentials are read only from the environment "
              "variable that llm.api_key_env names", file=sys.stderr)
        sys.exit(2)
    stderr = sys.stderr = _FailedJobLine(sys.stderr)
    try:
        _hydra_main()
        if _FAILED:
            raise _FAILED[0]
    except Terminated:
        print("error: terminated (SIGTERM); the run is marked KILLED", file=sys.stderr)
        sys.exit(143)
    except KeyboardInterrupt:
        print("error: interrupted (Ctrl-C); the run is marked KILLED", file=sys.stderr)
        sys.exit(130)
    except (PipelineError, HydraException, OmegaConfBaseException, OSError) as exc:
        if show_traceback:
            raise
        job = f"job [{stderr.overrides}]: " if stderr.overrides else ""
        print(f"error: {redact(job + one_line(exc))}{install_hint(str(exc))}", file=sys.stderr)
        sys.exit(2)
    except Exception as exc:
        if show_traceback:
            raise
        job = f"job [{stderr.overrides}]: " if stderr.overrides else ""
        print(f"error: {redact(job)}{type(exc).__name__}: {redact(one_line(exc))} "
              "(HYDRA_FULL_ERROR=1 shows the traceback)", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
