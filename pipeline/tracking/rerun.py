"""Rerun recordings written straight to ``<job output dir>/<name>.rrd``, no viewer.

Open one with ``rerun <file>.rrd``. Each recording carries a default blueprint so the viewer opens
on a useful layout; callers pass the views that fit what they log.
"""

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from pipeline.tracking.mlflow import MlflowRun

SIM_TIME = "sim_time"


def default_blueprint(views: Sequence[rrb.View] | None = None) -> rrb.Blueprint:
    """A grid of the given views (default: one 3D view and one time-series view of everything)."""
    views = list(views) if views else [rrb.Spatial3DView(origin="/world"), rrb.TimeSeriesView(origin="/")]
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


@contextmanager
def recording(out_dir: Path, name: str, app_id: str, run: MlflowRun | None = None,
              views: Sequence[rrb.View] | None = None) -> Iterator[rr.RecordingStream]:
    """Open ``out_dir/name.rrd`` for the application ``app_id`` (``tracking.rerun.app_id``); on exit
    flush it, tag its path on the MLflow run and upload it."""
    path = Path(out_dir) / f"{name}.rrd"
    rec_id = f"{name}-{run.run_id}" if run is not None else name
    rec = rr.RecordingStream(app_id, recording_id=rec_id, send_properties=False)
    rec.save(path, default_blueprint=default_blueprint(views))
    try:
        yield rec
    finally:
        rec.flush()
        rec.disconnect()
        if run is not None:
            run.set_tags({f"rerun.{name}": str(path)})
            run.log_artifact(path, "rerun")


def entity_paths(path: Path) -> set[str]:
    """Entity paths stored in an .rrd (reads the file back; used by tests and the report)."""
    from rerun.chunk import RrdReader

    return set(RrdReader(str(path)).store().schema().entity_paths())
