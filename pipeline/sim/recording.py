"""An episode in Rerun, on the ``sim_time`` timeline: terrain, robot links, lidar cloud, height
sequence, task state, commands and IMU. Logged next to the episode loop (``log_step``, held as columns
and sent in batches: ``tracking.rerun.Columns``) and once at the end at IMU rate (``log_imu``). A controller
logs its own entities where it computes them (``Controller.log``: the NMPC's plan, cost and λ; the
adaptation's prompt, answer and gate outcome) and names its views (``Controller.panels``); ``views`` lays
them all out."""

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.params import INPUT_NAMES, STATE_NAMES
from pipeline.sim.bullet import p
from pipeline.sim.episode import Episode, EpisodeLog, Observation
from pipeline.sim.loop import Panel
from pipeline.tracking.rerun import SIM_TIME, Columns

_WHEEL_AXIS = [np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)]  # cylinder z-axis onto the y axle


def views(panels: tuple[Panel, ...] = ()) -> rrb.Container:
    """The layout: the scene beside the height map; the task state, command, chassis contact and IMU; then
    the controller's own panels, a column each (the NMPC: its reference, cost, solve time and status; λ per
    unit group; the adaptation's text log). A view shows only what was logged: no controller gets another's
    panels."""
    scene = rrb.Vertical(rrb.Spatial3DView(origin="/world", name="robot, terrain, lidar, height sequence, plan"),
                         rrb.Spatial2DView(origin="/height_map", name="height map (m)"), row_shares=[3, 1])
    signals = rrb.Vertical(rrb.TimeSeriesView(origin="/state", name="task state s_t"),
                           rrb.TimeSeriesView(origin="/command", name="command u_t"),
                           rrb.TimeSeriesView(origin="/contact", name="chassis contact impulse (N·s)"),
                           rrb.TimeSeriesView(origin="/imu", name="IMU"))
    columns: dict[str, list[rrb.View]] = {}
    for panel in panels:
        view = rrb.TextLogView if panel.kind == "text" else rrb.TimeSeriesView
        columns.setdefault(panel.column, []).append(view(origin=panel.origin, name=panel.name))
    own = [rrb.Vertical(*column) for column in columns.values()]
    return rrb.Horizontal(scene, signals, *own, column_shares=[3, 2] + [2] * len(own))


def log_height_map(rec: rr.RecordingStream, episode: Episode) -> None:
    """The 2-D height map the height sequence is sampled from (Sec. III-B), as an image and as points in
    the scene (NaN, unseen cells, left out)."""
    hm = episode.height_map
    seen = np.isfinite(hm.heights)
    rec.log("height_map", rr.DepthImage(np.where(seen, hm.heights, 0.0).T[::-1].astype(np.float32), meter=1.0,
                                        colormap="viridis"))
    ix, iy = np.nonzero(seen)
    cells = np.column_stack([hm.x0 + (ix + 0.5) * hm.resolution, hm.y0 + (iy + 0.5) * hm.resolution,
                             hm.heights[ix, iy]])
    rec.log("world/height_map", rr.Points3D(cells, radii=hm.resolution / 4, colors=[(120, 200, 120)]))


def log_scene(rec: rr.RecordingStream, episode: Episode) -> None:
    """Static: terrain boxes, goal line and each robot link's geometry (in its own frame); the height map
    at the start."""
    rec.set_time(SIM_TIME, duration=0.0)
    log_height_map(rec, episode)
    terrain = episode.terrain
    boxes = terrain.boxes()
    if boxes:
        rec.log("world/terrain", rr.Boxes3D(centers=[((a + b) / 2, 0, h / 2) for a, b, h in boxes],
                                             half_sizes=[((b - a) / 2, terrain.width / 2, h / 2) for a, b, h in boxes],
                                             colors=[(150, 150, 150)]), static=True)
    gx, gz = terrain.goal_x, float(terrain.height(terrain.goal_x))
    rec.log("world/goal", rr.LineStrips3D([[(gx, -1, gz), (gx, 1, gz)]], colors=[(0, 200, 0)]), static=True)
    robot = episode.robot_spec
    ch = robot.chassis
    rec.log("world/robot/chassis/body", rr.Boxes3D(centers=[(0, 0, 0)], half_sizes=[(ch.length / 2, ch.width / 2,
                                                   ch.height / 2)], colors=[(230, 120, 30)]), static=True)
    for w in episode.model.wheels:
        width = robot.track.width if w.link.startswith("track") else robot.flipper.width
        rec.log(f"world/robot/{w.link}/shape", rr.Cylinders3D(lengths=[width], radii=[w.radius],
                                                               quaternions=[_WHEEL_AXIS], colors=[(40, 40, 40)]),
                static=True)
    for name, sign in episode.model.flippers.items():
        length = robot.flipper.length
        rec.log(f"world/robot/{name}/shape", rr.Boxes3D(centers=[(sign * length / 2, 0, 0)],
                                                         half_sizes=[(length / 2, robot.flipper.width / 2, 0.02)],
                                                         colors=[(200, 60, 60)]), static=True)


def log_step(cols: Columns, episode: Episode, obs: Observation, u: np.ndarray) -> None:
    """The cycle's pose of every link, lidar cloud, height sequence, state, command and contact impulse."""
    cols.set_time(obs.t)
    c, body = episode.client, episode.robot.body
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
    # the chassis box is logged in the base's inertial frame offset; links in their URDF frames
    cols.transform("world/robot/chassis", pos, quat)
    for name, index in episode.robot.link_index.items():
        if index >= 0:
            ls = p.getLinkState(body, index, computeForwardKinematics=True, physicsClientId=c)
            cols.transform(f"world/robot/{name}", ls[4], ls[5])
    cols.points("world/lidar", obs.points, 0.01, (30, 144, 255))
    n_m = (len(obs.height_sequence) - 1) // 2
    xs = obs.state[0] + np.arange(-n_m, n_m + 1) * float(episode.sim.sensing.d_m)
    cols.strip("world/height_sequence", np.stack([xs, np.full_like(xs, obs.y), obs.height_sequence], -1),
               0.01, (255, 215, 0))
    for name, value in zip(STATE_NAMES, obs.state, strict=True):
        cols.scalar(f"state/{name}", value)
    for name, value in zip(INPUT_NAMES, u, strict=True):
        cols.scalar(f"command/{name}", value)
    cols.scalar("contact/chassis_impulse", obs.chassis_impulse)


def log_imu(rec: rr.RecordingStream, log: EpisodeLog) -> None:
    a = log.arrays()
    if not len(a["imu_t"]):
        return
    times = [rr.TimeColumn(SIM_TIME, duration=a["imu_t"])]
    series = {**{f"imu/specific_force/{ax}": a["imu"][:, i] for i, ax in enumerate("xyz")},
              **{f"imu/angular_rate/{ax}": a["imu"][:, 3 + i] for i, ax in enumerate("xyz")},
              "imu/roll": a["imu_roll_pitch"][:, 0], "imu/pitch": a["imu_roll_pitch"][:, 1]}
    for entity, values in series.items():
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
