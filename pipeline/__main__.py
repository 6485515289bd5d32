"""``python -m pipeline stage=<name> [overrides]`` — the single entry point.

Errors in the input (config, overrides, files) end in one line naming the cause, on stderr, exit 2;
the full traceback is in the job's log file, or on screen with ``HYDRA_FULL_ERROR=1``. Ctrl-C ends
in one line (exit 130), SIGTERM too (exit 143); either way the run is marked KILLED. An override
shaped like an API key is refused before anything is written (keys come from the environment only).
"""

import os
import signal
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from pipeline import REPO_ROOT
from pipeline.errors import SECRET, PipelineError, Terminated, redact

_FAILED: list[Exception] = []  # a single run's failure, raised again once Hydra has returned


@hydra.main(version_base="1.3", config_path=str(REPO_ROOT / "conf"), config_name="config")
def _hydra_main(cfg: DictConfig) -> float | None:
    """Returns the metric named by ``objective`` (what a sweeper such as Optuna minimises), if any.

    A single run's exception is kept for ``main`` instead of raised through Hydra, which would first
    print its own "Error executing job" line; a multirun job's goes through Hydra to the sweeper."""
    from pipeline.app import run_job  # after composition: a bad override fails before heavy imports

    try:
        metrics = run_job(cfg)
    except Exception as exc:
        if HydraConfig.get().mode != RunMode.RUN:
            raise
        _FAILED.append(exc)
        return None
    return float(metrics[cfg.objective]) if cfg.get("objective") else None


def _terminate(*_: object) -> None:
    raise Terminated()


def one_line(exc: BaseException) -> str:
    """The message and the first line of each explicit cause, joined on one line.

    OmegaConf errors append ``full_key:``/``object_type=`` detail lines; only their first line is kept.
    """
    parts: list[str] = []
    while exc is not None:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        if isinstance(exc, OmegaConfBaseException):
            lines = lines[:1]
        text = " ".join(lines).split(" Config search path:")[0] or type(exc).__name__
        if text not in parts:
            parts.append(text)
        exc = exc.__cause__
    return " — ".join(parts)


def main() -> None:
    show_traceback = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"  # let exceptions reach us instead of Hydra's multi-line report
    signal.signal(signal.SIGTERM, _terminate)  # end runs KILLED, not FAILED or RUNNING
    if any(SECRET.search(arg) for arg in sys.argv[1:]):
        print("error: an override holds something shaped like an API key (not echoed); keys are read only from "
              "the environment variable that llm.api_key_env names", file=sys.stderr)
        sys.exit(2)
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
        print(f"error: {redact(one_line(exc))}", file=sys.stderr)
        sys.exit(2)
    except Exception as exc:
        if show_traceback:
            raise
        print(f"error: {type(exc).__name__}: {redact(one_line(exc))} (HYDRA_FULL_ERROR=1 shows the traceback)",
              file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
