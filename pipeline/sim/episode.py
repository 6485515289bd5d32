"""One episode: reset(terrain, seed) → step(u) → observation, in its own PyBullet DIRECT client.

Physics runs at ``sim.physics_hz``; a command u = [v, ω_f, ω_r] is held for ``sim.control_dt``.
Each control step returns the height sequence M_t, the task vector s_t, the history buffer B_t, the
IMU samples of the step and the chassis–terrain contact impulse. Success is the paper's: goal x
reached within ``sim.timeout_s`` without tipping (|roll| or |pitch| ≥ ``sim.tipover_deg``).
"""

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.sim.bullet import p
from pipeline.sim.robot import Robot, build_model
from pipeline.sim.sensors import (
    GRAVITY,
    HeightMap,
    HistoryBuffer,
    ImuModel,
    Lidar,
    height_sequence,
    roll_pitch,
    rotation,
    survey_cloud,
)
from pipeline.sim.specs import RobotSpec, SimSpec
from pipeline.sim.terrain import Terrain, load_into

SETTLE_S = 0.5  # zero-command settling before the clock starts


@dataclass
class Observation:
    t: float
    state: np.ndarray            # s_t = [x, z, θ_p, θ_f, θ_r]
    height_sequence: np.ndarray  # M_t, 2 n_m + 1 absolute ground heights (m)
    history: np.ndarray          # B_t, k × [x̃, z, θ_p, θ_f, θ_r, v, ω_f, ω_r]
    rates: np.ndarray            # [speed, front_rate, rear_rate, roll, roll_rate, pitch_rate, y, yaw], as logged
                                 # (episode.npz "rates"); read them by name below
    imu: np.ndarray              # IMU samples of the last control step, n × [ax, ay, az, wx, wy, wz]
    chassis_impulse: float       # Σ normal impulse chassis–terrain over the last control step (N·s)
    points: np.ndarray           # the lidar point cloud (world frame)

    # the rates by name (NumPy scalars, so arithmetic on them rounds exactly as on the array)
    speed = property(lambda self: self.rates[0], doc="The measured forward speed (m/s).")
    front_rate = property(lambda self: self.rates[1], doc="θ̇_f (rad/s).")
    rear_rate = property(lambda self: self.rates[2], doc="θ̇_r (rad/s).")
    roll = property(lambda self: self.rates[3], doc="φ (rad).")
    roll_rate = property(lambda self: self.rates[4], doc="φ̇ (rad/s).")
    pitch_rate = property(lambda self: self.rates[5], doc="θ̇_p, positive nose-up (rad/s).")
    y = property(lambda self: self.rates[6], doc="The lateral position (m): the 2-D model's x–z plane is offset by it.")
    yaw = property(lambda self: self.rates[7], doc="Heading relative to the start (rad).")


@dataclass
class EpisodeLog:
    """Everything an episode produced, at control rate and at IMU (physics) rate."""

    t: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    command: list[np.ndarray] = field(default_factory=list)
    height_sequence: list[np.ndarray] = field(default_factory=list)
    history: list[np.ndarray] = field(default_factory=list)
    rates: list[np.ndarray] = field(default_factory=list)
    chassis_impulse: list[float] = field(default_factory=list)
    imu_t: list[float] = field(default_factory=list)
    imu: list[np.ndarray] = field(default_factory=list)          # [ax, ay, az, wx, wy, wz], specific force
    linear_acceleration: list[np.ndarray] = field(default_factory=list)  # the same minus gravity (chassis frame)
    imu_roll_pitch: list[tuple[float, float]] = field(default_factory=list)
    true_speed: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, float) for k, v in vars(self).items()}


class Episode:
    def __init__(self, sim: SimSpec, robot: RobotSpec, terrain: Terrain, seed: int):
        self.sim, self.robot_spec, self.terrain, self.seed = sim, robot, terrain, seed
        self.dt = 1.0 / sim.physics_hz
        self.control_dt = sim.control_dt
        self.substeps = round(self.control_dt / self.dt)
        self.timeout = sim.timeout_s
        self.tip_limit = np.radians(sim.tipover_deg)
        lim = robot.limits
        self.u_max = np.array([lim.speed, lim.flipper_rate, lim.flipper_rate])
        self.scan_map = sim.heightmap.source == "scan"
        self.model = build_model(robot)
        self.client: int | None = None

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], terrain: Terrain, seed: int) -> "Episode":
        """The episode of a job's config (its ``sim`` and ``robot``) on ``terrain``."""
        return cls(SimSpec.from_config(cfg["sim"]), RobotSpec.from_config(cfg["robot"]), terrain, seed)

    # ----------------------------------------------------------------------------------- lifecycle
    def reset(self) -> Observation:
        self.close()
        self.rng = np.random.default_rng(self.seed)
        c = self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.dt, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=self.sim.solver_iterations, enableConeFriction=0,
                                    deterministicOverlappingPairs=1,
                                    solverResidualThreshold=self.sim.solver_residual_threshold,
                                    physicsClientId=c)
        load_into(c, self.terrain, Robot.TERRAIN_GROUP, Robot.TERRAIN_GROUP | Robot.ROBOT_GROUP, 1.0)
        jitter = self.sim.start_jitter
        x0 = self.terrain.start_x + float(self.rng.uniform(-1, 1) * jitter.x)
        yaw0 = np.radians(float(self.rng.uniform(-1, 1) * jitter.yaw_deg))
        r = self.robot_spec.track.wheel_radius
        z0 = float(self.terrain.height(x0)) + r + self.sim.start_z_clearance
        roll0, pitch0, yaw_extra = np.radians(np.asarray(self.sim.start_rpy_deg, float))
        quat = p.getQuaternionFromEuler([roll0, -pitch0, yaw0 + yaw_extra])
        self.robot = Robot(c, self.model, self.robot_spec, (x0, 0.0, z0))
        p.resetBasePositionAndOrientation(self.robot.body, (x0, 0.0, z0), quat, physicsClientId=c)
        self.lidar = Lidar.from_spec(self.sim.lidar, Robot.TERRAIN_GROUP)
        self.imu_model = ImuModel(self.sim.imu, self.dt, self.rng)
        self.buffer = HistoryBuffer(self.sim.sensing.history)
        hm = self.sim.heightmap
        x_range = (float(self.terrain.edges[0]), float(self.terrain.edges[-1]))
        y_range = (-hm.half_width, hm.half_width)
        self.height_map = HeightMap.empty(x_range, y_range, hm.resolution)
        if not self.scan_map:
            self.height_map.insert(survey_cloud(c, x_range, y_range, hm.resolution / 2, Robot.TERRAIN_GROUP))
        self.log = EpisodeLog()
        self.t, self.steps = 0.0, 0
        self.tipped = self.success = False
        self.yaw0 = yaw0
        for _ in range(int(SETTLE_S / self.dt)):
            self.robot.apply(0.0, 0.0, 0.0, self.dt)
            self._physics_step(record=False)
        return self._observe(np.zeros(3), np.empty((0, 6)), 0.0)

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(self.client)
            self.client = None

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------ stepping
    @property
    def done(self) -> bool:
        return self.tipped or self.success or self.t >= self.timeout - 1e-9

    def step(self, u: np.ndarray) -> Observation:
        """Hold u = [v, ω_f, ω_r] (clipped to the robot's limits) for one control period."""
        u = np.asarray(u, float)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"command {u} must be 3 finite numbers [v, ω_f, ω_r]")
        u = np.clip(u, -self.u_max, self.u_max)
        self.robot.apply(u[0], u[1], u[2], self.control_dt)
        samples, impulse = [], 0.0
        for _ in range(self.substeps):
            sample, imp = self._physics_step(record=True)
            samples.append(sample)
            impulse += imp
        self.steps += 1
        self.t = round(self.steps * self.control_dt, 9)
        return self._observe(u, np.array(samples), impulse)

    def _physics_step(self, record: bool) -> tuple[np.ndarray, float]:
        c, body = self.client, self.robot.body
        p.stepSimulation(physicsClientId=c)
        _, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
        rot = rotation(quat)
        lin, ang = (np.array(v) for v in p.getBaseVelocity(body, physicsClientId=c))
        sample = self.imu_model.sample(rot, lin, ang)
        gravity_body = rot[2] * GRAVITY  # Rᵀ (0, 0, g)
        impulse = self.dt * sum(cp[9] for cp in p.getContactPoints(bodyA=body, linkIndexA=-1, physicsClientId=c))
        roll, pitch = roll_pitch(rot)
        if abs(roll) >= self.tip_limit or abs(pitch) >= self.tip_limit:
            self.tipped = True
        if record:
            self.log.imu_t.append((len(self.log.imu_t) + 1) * self.dt)
            self.log.imu.append(sample)
            self.log.linear_acceleration.append(sample[:3] - gravity_body)
            self.log.imu_roll_pitch.append((roll, pitch))
            self.log.true_speed.append(float(np.linalg.norm(lin)))
        return sample, impulse

    def _observe(self, u: np.ndarray, imu: np.ndarray, impulse: float) -> Observation:
        c, body = self.client, self.robot.body
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
        pos = np.array(pos)
        lin, ang = (np.array(v) for v in p.getBaseVelocity(body, physicsClientId=c))
        rot = rotation(quat)
        roll, pitch = roll_pitch(rot)
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        th_f, th_r, dth_f, dth_r = self.robot.flipper_angles()
        state = np.array([pos[0], pos[2], pitch, th_f, th_r])
        self.success = bool(not self.tipped and pos[0] >= self.terrain.goal_x)
        body_rates = rot.T @ ang
        v_fwd = float((rot.T @ lin)[0])
        rates = np.array([v_fwd, dth_f, dth_r, roll, body_rates[0], -body_rates[1], pos[1], yaw - self.yaw0])
        points = self.lidar.scan(c, pos, quat, self.rng)
        if self.scan_map:
            self.height_map.insert(points)
        sen = self.sim.sensing
        m_t = height_sequence(self.height_map, pos[0], pos[1], yaw, sen.n_m, sen.d_m)
        self.buffer.push(state, u)
        history = self.buffer.map_attached(pos[0])
        obs = Observation(self.t, state, m_t, history, rates, imu, impulse, points)
        log = self.log
        log.t.append(self.t)
        log.state.append(state)
        log.command.append(u)
        log.height_sequence.append(m_t)
        log.history.append(history)
        log.rates.append(rates)
        log.chassis_impulse.append(impulse)
        return obs
