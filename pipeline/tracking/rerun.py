"""Rerun recordings written straight to ``<job output dir>/<name>.rrd``, no viewer.

Open one with ``rerun <file>.rrd``. Each recording carries a default blueprint so the viewer opens
on a useful layout; callers pass the views that fit what they log.
"""

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from pipeline.tracking.mlflow import MlflowRun

SIM_TIME = "sim_time"
FLUSH_BYTES = 1 << 20


def default_blueprint(views: rrb.Container | Sequence[rrb.View] | None = None) -> rrb.Blueprint:
    """A layout (a container), or a grid of the given views (default: one 3D view and one time series of everything)."""
    if isinstance(views, rrb.Container):
        return rrb.Blueprint(views, collapse_panels=True)
    views = list(views) if views else [rrb.Spatial3DView(origin="/world"), rrb.TimeSeriesView(origin="/")]
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


@contextmanager
def recording(out_dir: Path, name: str, app_id: str, run: MlflowRun | None = None,
              views: rrb.Container | Sequence[rrb.View] | None = None,
              recording_id: str | None = None) -> Iterator[rr.RecordingStream]:
    """Open ``out_dir/name.rrd`` for the application ``app_id`` (``tracking.rerun.app_id``); on exit
    flush it, tag its path on the MLflow run and upload it. ``recording_id`` (default ``name``): the same
    for the same config, so two runs of it give recordings ``rerun rrd compare`` finds equal."""
    path = Path(out_dir) / f"{name}.rrd"
    # chunks cut by size only, never by the batcher's clock: the same logging calls give the same file
    batching = rr.ChunkBatcherConfig(flush_tick=timedelta(days=1), flush_num_bytes=FLUSH_BYTES)
    rec = rr.RecordingStream(app_id, recording_id=recording_id or name, send_properties=False, batcher_config=batching)
    rec.set_log_time_enabled(False)  # data lives on the simulation (or log) timeline only: no wall clock
    rec.set_log_tick_enabled(False)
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
