"""``python -m pipeline stage=<name> [overrides]`` — the single entry point.

Errors in the input (config, overrides, files) end in one line naming the cause, on stderr, exit 2;
the full traceback is in the job's log file, or on screen with ``HYDRA_FULL_ERROR=1``.
"""

import os
import signal
import sys

import hydra
from hydra.errors import HydraException
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from pipeline import REPO_ROOT
from pipeline.errors import PipelineError


@hydra.main(version_base="1.3", config_path=str(REPO_ROOT / "conf"), config_name="config")
def _hydra_main(cfg: DictConfig) -> float | None:
    """Returns the metric named by ``objective`` (what a sweeper such as Optuna minimises), if any."""
    from pipeline.app import run_job  # after composition: a bad override fails before heavy imports

    metrics = run_job(cfg)
    return float(metrics[cfg.objective]) if cfg.get("objective") else None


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
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # end runs as KILLED/FAILED, not RUNNING
    try:
        _hydra_main()
    except (PipelineError, HydraException, OmegaConfBaseException, OSError) as exc:
        if show_traceback:
            raise
        print(f"error: {one_line(exc)}", file=sys.stderr)
        sys.exit(2)
    except Exception as exc:
        if show_traceback:
            raise
        print(f"error: {type(exc).__name__}: {one_line(exc)} (HYDRA_FULL_ERROR=1 shows the traceback)",
              file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
