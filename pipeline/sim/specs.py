"""The simulated world and robot declared before an episode is built: ``SimSpec`` (``conf/sim``: physics,
episode rules, sensing front end), ``RobotSpec`` (``conf/robot``: the NuBot's dimensions, masses,
friction and limits) and ``TerrainSpec`` (``conf/terrain``: a course and the ranges its geometry is drawn
from), frozen and checked once in ``from_config``. ``stages/`` builds them; ``Episode``,
``Robot`` and the sensors read no config.
"""

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import ConfigError
from pipeline.specs import build_spec

HEIGHT_MAP_SOURCES = ("prior", "scan")
TERRAIN_KINDS = ("flat", "block", "stairs_up", "stairs_down", "multi_height")


@dataclass(frozen=True)
class LidarSpec:
    """Sagittal fans of rays from ``mount`` (chassis frame), spread so that level ground is hit over
    ``ground_range`` from ``nominal_height``."""

    mount: tuple[float, float, float]
    azimuths_deg: tuple[float, ...]
    rays_per_fan: int
    ground_range: tuple[float, float]
    nominal_height: float
    range: float
    noise_std: float


@dataclass(frozen=True)
class HeightMapSpec:
    """The map M_t is sampled from (Alg. 1): a survey of the course before the run (``prior``) or the
    robot's own scans (``scan``)."""

    source: str
    resolution: float
    half_width: float


@dataclass(frozen=True)
class SensingSpec:
    """M_t: 2 n_m + 1 heights at spacing d_m; the history buffer B_t: k steps."""

    n_m: int
    d_m: float
    history: int


@dataclass(frozen=True)
class ImuSpec:
    accel_noise_std: float
    gyro_noise_std: float
    lowpass_hz: float


@dataclass(frozen=True)
class StartJitter:
    x: float
    yaw_deg: float


@dataclass(frozen=True)
class SimSpec:
    """``conf/sim``: physics at ``physics_hz``, a command held for ``control_dt``; an episode succeeds at the
    goal within ``timeout_s`` without tipping (|roll| or |pitch| ≥ ``tipover_deg``). Key by key, the ranges
    are ``checks.RULES``'; this spec owns the structure and the types."""

    physics_hz: int
    control_dt: float
    solver_iterations: int
    solver_residual_threshold: float
    timeout_s: float
    tipover_deg: float
    impact_impulse: float
    start_z_clearance: float
    start_jitter: StartJitter
    start_rpy_deg: tuple[float, float, float]
    lidar: LidarSpec
    heightmap: HeightMapSpec
    sensing: SensingSpec
    imu: ImuSpec

    @classmethod
    def from_config(cls, sim: Mapping[str, Any]) -> "SimSpec":
        """``sim``: ``cfg.sim``."""
        spec = build_spec(cls, sim, "sim")
        if spec.heightmap.source not in HEIGHT_MAP_SOURCES:
            raise ConfigError(f"sim.heightmap.source={spec.heightmap.source!r}; use prior or scan")
        return spec


@dataclass(frozen=True)
class Masses:
    chassis: float
    track: float
    flipper: float


@dataclass(frozen=True)
class ChassisSpec:
    length: float
    width: float
    height: float
    z_offset: float


@dataclass(frozen=True)
class TrackSpec:
    wheel_radius: float
    width: float
    wheel_base: float
    lateral_offset: float
    wheels_per_side: int


@dataclass(frozen=True)
class FlipperSpec:
    pivot_x: float
    lateral_offset: float
    length: float
    wheels: int
    root_radius: float
    tip_radius: float
    width: float
    plate_half_height: float


@dataclass(frozen=True)
class Friction:
    wheel: float
    chassis: float
    flipper_plate: float


@dataclass(frozen=True)
class Limits:
    """|v|, |ω_f|, |ω_r|, |θ_f|, |θ_r| and the joints' torques: the simulator's actuator limits."""

    speed: float
    flipper_rate: float
    flipper_angle: float
    wheel_torque: float
    flipper_torque: float


@dataclass(frozen=True)
class RobotSpec:
    """``conf/robot``: the articulated tracked robot, SI units, angles in rad."""

    name: str
    mass: Masses
    wheel_mass: float
    wheel_shape: str
    chassis: ChassisSpec
    track: TrackSpec
    flipper: FlipperSpec
    friction: Friction
    limits: Limits

    @classmethod
    def from_config(cls, robot: Mapping[str, Any]) -> "RobotSpec":
        """``robot``: ``cfg.robot``."""
        spec = build_spec(cls, robot, "robot")
        if spec.wheel_shape not in ("cylinder", "sphere"):
            raise ConfigError(f"robot.wheel_shape={spec.wheel_shape!r}; use cylinder or sphere")
        if spec.track.wheels_per_side < 2 or spec.flipper.wheels < 2:
            raise ConfigError("robot.track.wheels_per_side and robot.flipper.wheels must be ≥ 2")
        return spec


@dataclass(frozen=True)
class TerrainSpec:
    """``conf/terrain``: a course of ``kind`` from ``start_x`` with its feature at ``feature_x`` and its goal at
    ``goal_x`` (null: ``goal_margin`` past the feature). The geometry keys a kind uses (a block's ``height``
    and ``length``; stairs' ``steps``, ``riser``, ``tread`` and ``landing``; the course's ``heights`` and
    ``gap``) may be drawn per episode from ``randomize`` ranges."""

    name: str
    kind: str
    start_x: float
    feature_x: float
    goal_x: float | None
    goal_margin: float
    width: float
    map_resolution: float
    randomize: dict[str, tuple[float, float]] = field(default_factory=dict)
    height: float | None = None
    length: float | None = None
    steps: int | None = None
    riser: float | None = None
    tread: float | None = None
    landing: float | None = None
    heights: tuple[float, ...] | None = None
    gap: float | None = None

    @classmethod
    def from_config(cls, terrain: Mapping[str, Any], where: str = "terrain") -> "TerrainSpec":
        """``terrain``: ``cfg.terrain`` (or one of a group's terrains, ``where`` naming it)."""
        spec = build_spec(cls, terrain, where)
        if spec.kind not in TERRAIN_KINDS:
            raise ConfigError(f"{where}.kind={spec.kind!r}; use one of {', '.join(TERRAIN_KINDS)}")
        return spec


@dataclass(frozen=True)
class RewardSpec:
    """FTR-Bench's crossing reward, per control step (``gym_env.py``'s docstring names each term)."""

    stall: float
    stall_steps: int
    stall_dx: float
    height: float
    pitch: float
    pitch_deg: dict[str, float]
    roll: float
    rates: tuple[float, float, float]
    goal: float
    rollover: float


@dataclass(frozen=True)
class GymSpec:
    """``ppo.gym``: the RL baseline's task. ``flippers``: [ω_f, ω_r] at ``speed``; ``full``: [v, ω_f, ω_r]."""

    action: str
    speed: float
    reward: RewardSpec

    @classmethod
    def from_config(cls, gym: Mapping[str, Any]) -> "GymSpec":
        """``gym``: ``cfg.ppo.gym``."""
        spec = build_spec(cls, gym, "ppo.gym")
        if spec.action not in ("flippers", "full"):
            raise ConfigError(f"ppo.gym.action={spec.action!r}; use flippers or full")
        if "default" not in spec.reward.pitch_deg:
            raise ConfigError("ppo.gym.reward.pitch_deg: needs a default (degrees) beside any per-terrain value")
        return spec


@dataclass(frozen=True)
class GymEnvSpec:
    """``lgnmpc/TrackedRobot-v0`` on one terrain: the simulator, the robot and the task."""

    sim: SimSpec
    robot: RobotSpec
    terrain: TerrainSpec
    gym: GymSpec

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], terrain: Mapping[str, Any] | None = None,
                    where: str = "terrain") -> "GymEnvSpec":
        """The env of a job's config, on ``terrain`` (default ``cfg.terrain``; ``where`` names it)."""
        return cls(SimSpec.from_config(cfg["sim"]), RobotSpec.from_config(cfg["robot"]),
                   TerrainSpec.from_config(cfg["terrain"] if terrain is None else terrain, where),
                   GymSpec.from_config(cfg["ppo"]["gym"]))
