"""The tracked robot: URDF generated from ``conf/robot``, loaded into a PyBullet client.

Tracks are rows of velocity-controlled wheels (as FTR-Bench models them); the wheels are spheres,
so each wheel–terrain pair yields one contact point (cylinders yield up to four): the solver's
work, most of a step, scales with contacts. Flippers are revolute links, the front pair and the rear
pair each driven as one coaxial pair by position control along a rate-integrated target.
"""

import itertools
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.sim.bullet import p
from pipeline.sim.specs import RobotSpec

_COUNTER = itertools.count()


@dataclass(frozen=True)
class Wheel:
    link: str
    parent: str
    xyz: tuple[float, float, float]
    radius: float


@dataclass
class RobotModel:
    """Geometry derived once from config; the URDF text and the wheel/flipper tables."""

    urdf: str
    wheels: list[Wheel]
    flippers: dict[str, int]  # link name → +1 for the front pair, -1 for the rear pair


def _box_inertia(m: float, lx: float, ly: float, lz: float) -> tuple[float, float, float]:
    return m * (ly**2 + lz**2) / 12, m * (lx**2 + lz**2) / 12, m * (lx**2 + ly**2) / 12


def _link(name: str, mass: float, inertia: tuple[float, float, float], visual: str, collision: str | None,
          origin: str = "0 0 0", rpy: str = "0 0 0") -> str:
    ixx, iyy, izz = inertia
    at = f"<origin xyz='{origin}' rpy='{rpy}'/>"
    col = f"<collision>{at}<geometry>{collision}</geometry></collision>" if collision else ""
    return (f"<link name='{name}'><inertial><origin xyz='{origin}'/><mass value='{mass}'/>"
            f"<inertia ixx='{ixx:.6g}' iyy='{iyy:.6g}' izz='{izz:.6g}' ixy='0' ixz='0' iyz='0'/></inertial>"
            f"<visual>{at}<geometry>{visual}</geometry></visual>{col}</link>")


def build_model(robot: RobotSpec) -> RobotModel:
    """URDF of chassis + 2 tracks + 4 flippers with the NuBot dimensions of ``conf/robot``."""
    tr, fl, ms, ch = robot.track, robot.flipper, robot.mass, robot.chassis
    wheel_mass = robot.wheel_mass
    n_track = 2 * tr.wheels_per_side
    chassis_mass = ms.chassis + 2 * ms.track - n_track * wheel_mass
    half = tr.wheel_base / 2
    track_x = np.linspace(-half, half, tr.wheels_per_side)
    links = [_link("chassis", chassis_mass, _box_inertia(chassis_mass, ch.length, ch.width, ch.height),
                   f"<box size='{ch.length} {ch.width} {ch.height}'/>",
                   f"<box size='{ch.length} {ch.width} {ch.height}'/>", origin=f"0 0 {ch.z_offset}")]
    joints: list[str] = []
    wheels: list[Wheel] = []

    def add_wheel(name: str, parent: str, xyz: tuple[float, float, float], r: float, width: float) -> None:
        inertia = (0.4 * wheel_mass * r**2,) * 3
        if robot.wheel_shape == "sphere":
            geom, rpy = f"<sphere radius='{r}'/>", "0 0 0"
        else:  # cylinder, axis along the wheel's y axle
            geom, rpy = f"<cylinder radius='{r}' length='{width}'/>", "1.5708 0 0"
        links.append(_link(name, wheel_mass, inertia, geom, geom, rpy=rpy))
        joints.append(f"<joint name='{name}_joint' type='continuous'><parent link='{parent}'/><child link='{name}'/>"
                      f"<origin xyz='{xyz[0]:.5f} {xyz[1]:.5f} {xyz[2]:.5f}'/><axis xyz='0 1 0'/></joint>")
        wheels.append(Wheel(name, parent, xyz, r))

    for side, y in (("left", tr.lateral_offset), ("right", -tr.lateral_offset)):
        for i, x in enumerate(track_x):
            add_wheel(f"track_{side}_{i}", "chassis", (float(x), y, 0.0), float(tr.wheel_radius), float(tr.width))

    flippers: dict[str, int] = {}
    limit = robot.limits.flipper_angle
    fl_mass = ms.flipper - fl.wheels * wheel_mass
    for end, sign in (("front", 1), ("rear", -1)):
        for side, y in (("left", fl.lateral_offset), ("right", -fl.lateral_offset)):
            name = f"flipper_{end}_{side}"
            lx = fl.length
            # a plate between the flipper's wheels, inside their envelope, so no stair nose passes through
            plate = f"<box size='{lx} {fl.width} {2 * fl.plate_half_height}'/>"
            links.append(_link(name, fl_mass, _box_inertia(fl_mass, lx, fl.width, 0.04), plate, plate,
                               origin=f"{sign * lx / 2} 0 0"))
            # positive joint angle raises the tip: about -y for the front pair, +y for the rear pair
            joints.append(f"<joint name='{name}_joint' type='revolute'><parent link='chassis'/><child link='{name}'/>"
                          f"<origin xyz='{sign * fl.pivot_x} {y} 0'/><axis xyz='0 {-sign} 0'/>"
                          f"<limit lower='{-limit}' upper='{limit}' effort='{robot.limits.flipper_torque}' "
                          f"velocity='{robot.limits.flipper_rate}'/></joint>")
            flippers[name] = sign
            for i, (d, r) in enumerate(zip(np.linspace(0.0, fl.length, fl.wheels),
                                           np.linspace(fl.root_radius, fl.tip_radius, fl.wheels), strict=True)):
                add_wheel(f"{name}_wheel_{i}", name, (float(sign * d), 0.0, 0.0), float(r), float(fl.width))
    body = "\n".join(links + joints)
    urdf = f"<?xml version='1.0'?>\n<robot name='tracked_robot'>\n{body}\n</robot>\n"
    return RobotModel(urdf, wheels, flippers)


class Robot:
    """A loaded robot in one PyBullet client: commands in, chassis/flipper state out."""

    TERRAIN_GROUP, ROBOT_GROUP = 1, 2

    def __init__(self, client: int, model: RobotModel, robot: RobotSpec, start_xyz: tuple[float, float, float]):
        self.client, self.model = client, model
        # PyBullet caches URDFs by file name within a process: every load gets a fresh name.
        with tempfile.NamedTemporaryFile("w", suffix=f"_{next(_COUNTER)}.urdf", delete=False) as f:
            f.write(model.urdf)
        self.body = p.loadURDF(f.name, start_xyz, [0, 0, 0, 1], physicsClientId=client,
                               flags=p.URDF_USE_IMPLICIT_CYLINDER)
        Path(f.name).unlink()
        self.joint_index = {p.getJointInfo(self.body, j, physicsClientId=client)[1].decode(): j
                            for j in range(p.getNumJoints(self.body, physicsClientId=client))}
        self.link_index = {p.getJointInfo(self.body, j, physicsClientId=client)[12].decode(): j
                           for j in range(p.getNumJoints(self.body, physicsClientId=client))}
        self.link_index["chassis"] = -1
        self.wheel_joints = [self.joint_index[f"{w.link}_joint"] for w in model.wheels]
        self.wheel_radii = np.array([w.radius for w in model.wheels])
        self.front = [self.joint_index[f"flipper_front_{s}_joint"] for s in ("left", "right")]
        self.rear = [self.joint_index[f"flipper_rear_{s}_joint"] for s in ("left", "right")]
        fr = robot.friction
        friction = {self.link_index[w.link]: fr.wheel for w in model.wheels}
        friction.update({self.link_index[name]: fr.flipper_plate for name in model.flippers})
        for link in [-1, *self.link_index.values()]:
            p.changeDynamics(self.body, link, lateralFriction=friction.get(link, fr.chassis),
                             rollingFriction=0.0, spinningFriction=0.0, restitution=0.0,
                             physicsClientId=client)
            p.setCollisionFilterGroupMask(self.body, link, self.ROBOT_GROUP, self.TERRAIN_GROUP,
                                          physicsClientId=client)
        # Flippers are position-controlled along targets integrated from the commanded rates.
        self.flipper_target = np.zeros(2)
        lim = robot.limits
        self.wheel_torques = [lim.wheel_torque] * len(self.wheel_joints)
        self.angle_limit, self.flipper_torque = lim.flipper_angle, lim.flipper_torque
        self.flipper_rate = lim.flipper_rate
        for j in self.wheel_joints + self.front + self.rear:
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0, physicsClientId=client)

    def apply(self, v: float, w_front: float, w_rear: float, dt: float) -> None:
        """Hold u = [v, ω_f, ω_r] for the next dt: wheel speeds v/r_i, flipper targets advance by ω·dt."""
        p.setJointMotorControlArray(self.body, self.wheel_joints, p.VELOCITY_CONTROL,
                                    targetVelocities=(v / self.wheel_radii).tolist(), forces=self.wheel_torques,
                                    physicsClientId=self.client)
        rates = np.array([w_front, w_rear])
        self.flipper_target = np.clip(self.flipper_target + rates * dt, -self.angle_limit, self.angle_limit)
        for joints, target in ((self.front, self.flipper_target[0]), (self.rear, self.flipper_target[1])):
            for j in joints:
                p.setJointMotorControl2(self.body, j, p.POSITION_CONTROL, targetPosition=float(target),
                                        force=self.flipper_torque, maxVelocity=self.flipper_rate,
                                        positionGain=0.3, physicsClientId=self.client)

    def flipper_angles(self) -> tuple[float, float, float, float]:
        """(θ_f, θ_r, θ̇_f, θ̇_r): each pair's mean joint angle and rate."""
        states = p.getJointStates(self.body, self.front + self.rear, physicsClientId=self.client)
        q = [s[0] for s in states]
        dq = [s[1] for s in states]
        return (q[0] + q[1]) / 2, (q[2] + q[3]) / 2, (dq[0] + dq[1]) / 2, (dq[2] + dq[3]) / 2
