"""Rerun recordings written straight to ``<job output dir>/<name>.rrd``, no viewer.

Open one with ``rerun <file>.rrd``. Each recording carries a default blueprint so the viewer opens
on a useful layout; callers pass the views that fit what they log.
"""

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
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


class Columns:
    """A loop's per-cycle entities, held in memory and sent as columns (``rr.send_columns``): one call per
    entity every ``flush_rows`` time steps and at ``send()``, instead of one ``rr.log`` per entity per cycle.
    Each entity keeps its own time index, so one logged on some cycles only is exact; an entity's style
    (radius, colour) is the first one given, logged once as static. The same calls give the same recording."""

    def __init__(self, rec: rr.RecordingStream, timeline: str = SIM_TIME, flush_rows: int = 200) -> None:
        self.rec, self.timeline, self.flush_rows = rec, timeline, flush_rows
        self.t, self._times = 0.0, 0
        self._rows: dict[tuple[str, str], list[tuple[float, Any]]] = {}
        self._styled: set[str] = set()

    def set_time(self, t: float) -> None:
        """The time of the rows that follow; every ``flush_rows`` times, what is held is sent."""
        self.t, self._times = float(t), self._times + 1
        if self._times % self.flush_rows == 0:
            self.send()

    def _add(self, entity: str, kind: str, value: Any) -> None:
        self._rows.setdefault((entity, kind), []).append((self.t, value))

    def _style(self, entity: str, archetype: type, radius: float, color: tuple[int, int, int]) -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            self.rec.log(entity, archetype.from_fields(radii=radius, colors=[color]), static=True)

    def scalar(self, entity: str, value: float) -> None:
        self._add(entity, "scalar", float(value))

    def transform(self, entity: str, translation: Sequence[float], quaternion: Sequence[float]) -> None:
        self._add(entity, "transform", (translation, quaternion))

    def text(self, entity: str, text: str, level: str = "INFO") -> None:
        self._add(entity, "text", (text, level))

    def points(self, entity: str, positions: np.ndarray, radius: float, color: tuple[int, int, int]) -> None:
        self._style(entity, rr.Points3D, radius, color)
        self._add(entity, "points", np.asarray(positions, float).reshape(-1, 3))

    def strip(self, entity: str, strip: np.ndarray, radius: float, color: tuple[int, int, int]) -> None:
        self._style(entity, rr.LineStrips3D, radius, color)
        self._add(entity, "strip", np.asarray(strip, float).reshape(-1, 3))

    def send(self) -> None:
        """Everything held so far, one ``send_columns`` per entity."""
        for (entity, kind), rows in self._rows.items():
            times = [rr.TimeColumn(self.timeline, duration=np.array([t for t, _ in rows]))]
            values = [v for _, v in rows]
            if kind == "scalar":
                columns = rr.Scalars.columns(scalars=np.array(values))
            elif kind == "transform":
                columns = rr.Transform3D.columns(translation=np.array([v[0] for v in values], float),
                                                 quaternion=np.array([v[1] for v in values], float))
            elif kind == "text":
                columns = rr.TextLog.columns(text=[v[0] for v in values], level=[v[1] for v in values])
            elif kind == "points":
                columns = rr.Points3D.columns(positions=np.concatenate(values)).partition([len(v) for v in values])
            else:
                columns = rr.LineStrips3D.columns(strips=values)
            self.rec.send_columns(entity, indexes=times, columns=columns)
        self._rows.clear()


def entity_paths(path: Path) -> set[str]:
    """Entity paths stored in an .rrd (reads the file back; used by tests and the report)."""
    from rerun.chunk import RrdReader

    return set(RrdReader(str(path)).store().schema().entity_paths())


def blueprint_views(path: Path) -> dict[str, str]:
    """The views of an .rrd's default blueprint, name → origin (reads the file back; used by tests)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    views = {}
    for entry in reader.blueprints():
        for chunk in reader.store(store=entry).stream():
            batch = chunk.to_record_batch()
            columns = {f.name: batch.column(f.name).to_pylist() for f in batch.schema}
            if "ViewBlueprint:space_origin" in columns:
                for [name], [origin] in zip(columns["ViewBlueprint:display_name"],
                                            columns["ViewBlueprint:space_origin"], strict=True):
                    views[name] = origin
    return views
