"""An episode in Rerun, on the ``sim_time`` timeline: terrain, robot links, lidar cloud, height
sequence, task state, commands and IMU. Logged next to the episode loop (``log_step``) and once
at the end at IMU rate (``log_imu``)."""

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.params import INPUT_NAMES, STATE_NAMES
from pipeline.sim.bullet import p
from pipeline.sim.episode import Episode, EpisodeLog, Observation
from pipeline.tracking.rerun import SIM_TIME

_WHEEL_AXIS = [np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)]  # cylinder z-axis onto the y axle


def views() -> list[rrb.View]:
    return [rrb.Spatial3DView(origin="/world", name="robot, terrain, lidar, height sequence"),
            rrb.TimeSeriesView(origin="/state", name="task state s_t"),
            rrb.TimeSeriesView(origin="/command", name="command u_t"),
            rrb.TimeSeriesView(origin="/imu", name="IMU"),
            rrb.TimeSeriesView(origin="/adapt/lambda", name="λ (language-guided updates)")]


def log_scene(rec: rr.RecordingStream, episode: Episode) -> None:
    """Static: terrain boxes, goal line and each robot link's geometry (in its own frame)."""
    terrain = episode.terrain
    boxes = terrain.boxes()
    if boxes:
        rec.log("world/terrain", rr.Boxes3D(centers=[((a + b) / 2, 0, h / 2) for a, b, h in boxes],
                                             half_sizes=[((b - a) / 2, terrain.width / 2, h / 2) for a, b, h in boxes],
                                             colors=[(150, 150, 150)]), static=True)
    gx, gz = terrain.goal_x, float(terrain.height(terrain.goal_x))
    rec.log("world/goal", rr.LineStrips3D([[(gx, -1, gz), (gx, 1, gz)]], colors=[(0, 200, 0)]), static=True)
    cfg = episode.robot_cfg
    ch = cfg.chassis
    rec.log("world/robot/chassis/body", rr.Boxes3D(centers=[(0, 0, 0)], half_sizes=[(ch.length / 2, ch.width / 2,
                                                   ch.height / 2)], colors=[(230, 120, 30)]), static=True)
    for w in episode.model.wheels:
        width = cfg.track.width if w.link.startswith("track") else cfg.flipper.width
        rec.log(f"world/robot/{w.link}/shape", rr.Cylinders3D(lengths=[width], radii=[w.radius],
                                                               quaternions=[_WHEEL_AXIS], colors=[(40, 40, 40)]),
                static=True)
    for name, sign in episode.model.flippers.items():
        length = cfg.flipper.length
        rec.log(f"world/robot/{name}/shape", rr.Boxes3D(centers=[(sign * length / 2, 0, 0)],
                                                         half_sizes=[(length / 2, cfg.flipper.width / 2, 0.02)],
                                                         colors=[(200, 60, 60)]), static=True)


def log_step(rec: rr.RecordingStream, episode: Episode, obs: Observation, u: np.ndarray) -> None:
    rec.set_time(SIM_TIME, duration=obs.t)
    c, body = episode.client, episode.robot.body
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
    # the chassis box is logged in the base's inertial frame offset; links in their URDF frames
    rec.log("world/robot/chassis", rr.Transform3D(translation=pos, quaternion=quat))
    for name, index in episode.robot.link_index.items():
        if index >= 0:
            ls = p.getLinkState(body, index, computeForwardKinematics=True, physicsClientId=c)
            rec.log(f"world/robot/{name}", rr.Transform3D(translation=ls[4], quaternion=ls[5]))
    rec.log("world/lidar", rr.Points3D(obs.points, radii=0.01, colors=[(30, 144, 255)]))
    n_m = (len(obs.height_sequence) - 1) // 2
    xs = obs.state[0] + np.arange(-n_m, n_m + 1) * float(episode.sim.sensing.d_m)
    rec.log("world/height_sequence", rr.LineStrips3D([np.stack([xs, np.full_like(xs, obs.y),
                                                                obs.height_sequence], -1)],
                                                     colors=[(255, 215, 0)], radii=0.01))
    for name, value in zip(STATE_NAMES, obs.state, strict=True):
        rec.log(f"state/{name}", rr.Scalars(float(value)))
    for name, value in zip(INPUT_NAMES, u, strict=True):
        rec.log(f"command/{name}", rr.Scalars(float(value)))
    rec.log("contact/chassis_impulse", rr.Scalars(obs.chassis_impulse))


def log_plan(rec: rr.RecordingStream, mpc) -> None:
    """The NMPC cycle just solved: predicted horizon (x–z path), cost and its terms, solve time, status."""
    if mpc.predicted is not None:
        path = np.column_stack([mpc.predicted[:, 0], np.zeros(len(mpc.predicted)), mpc.predicted[:, 1]])
        rec.log("world/nmpc/predicted", rr.LineStrips3D([path], colors=[(0, 200, 255)], radii=0.008))
    rec.log("nmpc/cost", rr.Scalars(float(mpc.stats.cost[-1])))
    for name, value in mpc.stats.cost_terms[-1].items():
        rec.log(f"nmpc/cost_terms/{name}", rr.Scalars(value))
    rec.log("nmpc/solve_ms", rr.Scalars(mpc.stats.solve_ms[-1]))
    rec.log("nmpc/status", rr.TextLog(mpc.stats.status[-1]))


def log_update(rec: rr.RecordingStream, update) -> None:
    """A language-guided update (a frozen cycle): instruction, answer, gate outcome and the new λ."""
    rec.log("adapt/instruction", rr.TextLog(update.instruction))
    outcome = update.error or update.gate.get("rejected") or f"applied {sorted(update.changed)}"
    rec.log("adapt/outcome", rr.TextLog(f"{'cached' if update.cached else 'called'} {update.key[:12]}: {outcome}"))
    rec.log("adapt/response", rr.TextLog(update.response[:2000]))
    for name, value in update.after.items():
        rec.log(f"adapt/lambda/{name}", rr.Scalars(value))
    rec.log("nmpc/status", rr.TextLog("frozen: λ update"))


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
