"""Sensing front end (Sec. III-A/B): lidar point cloud → local height map → height sequence M_t,
the map-attached history buffer B_t, and an IMU model. Conventions: see ``pipeline.sim``.
"""

import warnings
from collections import deque
from dataclasses import dataclass

import numpy as np

from pipeline.errors import InputError
from pipeline.sim.bullet import p
from pipeline.sim.specs import ImuSpec, LidarSpec

GRAVITY = 9.81


def rotation(quat: tuple[float, float, float, float]) -> np.ndarray:
    return np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)


def roll_pitch(rot: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) of a chassis rotation in the project's convention: pitch positive nose-up.

    With PyBullet's R = R_z(yaw) R_y(pitch_pb) R_x(roll): R₂₀ = −sin pitch_pb, and pitch = −pitch_pb.
    """
    return float(np.arctan2(rot[2, 1], rot[2, 2])), float(np.arcsin(np.clip(rot[2, 0], -1.0, 1.0)))


# ------------------------------------------------------------------------------------------- lidar
@dataclass(frozen=True)
class Lidar:
    """Fans of rays ahead and behind, fixed to the chassis; rays see the terrain only.

    Beam elevations are chosen so that, on level ground, the hits are evenly spaced in distance
    (``ground_range``, ``rays_per_fan``) — uniform elevation steps would leave the far cells of the
    height sequence empty. Rays pass through the robot's own links (collision mask), as if the map
    had been accumulated while driving.
    """

    directions: np.ndarray  # (R, 3) unit vectors in the chassis frame
    mount: np.ndarray
    max_range: float
    noise_std: float
    mask: int

    @classmethod
    def from_spec(cls, spec: LidarSpec, mask: int) -> "Lidar":
        az = np.radians(np.asarray(spec.azimuths_deg, float))
        ground = np.linspace(spec.ground_range[0], spec.ground_range[1], spec.rays_per_fan)
        el = -np.arctan2(spec.nominal_height, ground)
        dirs = []
        for heading in (0.0, np.pi):
            a, e = np.meshgrid(az + heading, el)
            dirs.append(np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3))
        return cls(np.concatenate(dirs), np.asarray(spec.mount, float), spec.range, spec.noise_std, mask)

    def scan(self, client: int, pos: np.ndarray, quat, rng: np.random.Generator) -> np.ndarray:
        """World-frame N×3 points where rays hit the terrain (misses dropped)."""
        rot = rotation(quat)
        origin = pos + rot @ self.mount
        dirs = self.directions @ rot.T
        hits = p.rayTestBatch(np.broadcast_to(origin, dirs.shape).tolist(), (origin + self.max_range * dirs).tolist(),
                              collisionFilterMask=self.mask, physicsClientId=client)
        frac = np.array([h[2] for h in hits])
        ok = np.array([h[0] >= 0 for h in hits])
        rng_noise = rng.normal(0.0, self.noise_std, ok.sum()) if self.noise_std > 0 else 0.0
        dist = frac[ok] * self.max_range + rng_noise
        return origin + dirs[ok] * dist[:, None]


def survey_cloud(client: int, x_range: tuple[float, float], y_range: tuple[float, float], spacing: float,
                 mask: int, top: float = 5.0) -> np.ndarray:
    """A prior point cloud P of the scene: vertical rays on a grid (a survey scan, Alg. 1 offline)."""
    xs = np.arange(x_range[0] + spacing / 2, x_range[1], spacing)
    ys = np.arange(y_range[0] + spacing / 2, y_range[1], spacing)
    gx, gy = (g.ravel() for g in np.meshgrid(xs, ys, indexing="ij"))
    points = []
    for i in range(0, len(gx), 4096):  # rayTestBatch's batch limit
        sl = slice(i, i + 4096)
        starts = np.stack([gx[sl], gy[sl], np.full(len(gx[sl]), top)], -1)
        ends = starts.copy()
        ends[:, 2] = -1.0
        hits = p.rayTestBatch(starts.tolist(), ends.tolist(), collisionFilterMask=mask, physicsClientId=client)
        points += [h[3] for h in hits if h[0] >= 0]
    return np.array(points)


# -------------------------------------------------------------------------------------- height map
@dataclass
class HeightMap:
    """A world-aligned grid of ground heights; NaN where nothing was seen yet.

    ``insert`` writes, for every cell a point cloud hits, the highest point of that cloud in the
    cell (a stair riser's cell reads its nose: within one cell of the true edge). Inserting each
    scan into one map accumulates it over time, as the paper's ExtractHeightMap(P) does offline.
    """

    x0: float
    y0: float
    resolution: float
    heights: np.ndarray  # (nx, ny)

    @classmethod
    def empty(cls, x_range: tuple[float, float], y_range: tuple[float, float], resolution: float) -> "HeightMap":
        nx = int(np.ceil((x_range[1] - x_range[0]) / resolution))
        ny = int(np.ceil((y_range[1] - y_range[0]) / resolution))
        return cls(float(x_range[0]), float(y_range[0]), resolution, np.full((nx, ny), np.nan))

    def insert(self, points: np.ndarray) -> "HeightMap":
        points = np.asarray(points, float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"point cloud has shape {points.shape}; expected N×3")
        nx, ny = self.heights.shape
        ix = np.floor((points[:, 0] - self.x0) / self.resolution).astype(int)
        iy = np.floor((points[:, 1] - self.y0) / self.resolution).astype(int)
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & np.isfinite(points[:, 2])
        scan = np.full((nx, ny), -np.inf)
        np.maximum.at(scan, (ix[ok], iy[ok]), points[ok, 2])
        hit = np.isfinite(scan)
        self.heights[hit] = scan[hit]
        return self

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ix = np.floor((x - self.x0) / self.resolution).astype(int)
        iy = np.floor((y - self.y0) / self.resolution).astype(int)
        nx, ny = self.heights.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.full(np.shape(x), np.nan)
        out[inside] = self.heights[ix[inside], iy[inside]]
        return out

    def column_max(self, x: np.ndarray) -> np.ndarray:
        """Max over the map's width at each x (a lateral fallback for cells not seen)."""
        ix = np.floor((x - self.x0) / self.resolution).astype(int)
        out = np.full(np.shape(x), np.nan)
        ok = (ix >= 0) & (ix < self.heights.shape[0])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
            cols = np.nanmax(self.heights, axis=1)
        out[ok] = cols[ix[ok]]
        return out


def build_height_map(points: np.ndarray, center_xy: tuple[float, float], resolution: float, half_length: float,
                     half_width: float) -> HeightMap:
    """Any N×3 point cloud (simulated or recorded) → local height map around ``center_xy``."""
    x, y = center_xy
    return HeightMap.empty((x - half_length, x + half_length), (y - half_width, y + half_width),
                           resolution).insert(points)


def height_sequence(hmap: HeightMap, x: float, y: float, yaw: float, n_m: int, d_m: float) -> np.ndarray:
    """M_t = {h(x_t + i d_m) | i = −n_m..n_m} (eq. 5a) along the heading through the COM.

    Cells the lidar did not see fall back to the lateral column maximum, then to linear
    interpolation between seen samples (nearest at the ends).
    """
    i = np.arange(-n_m, n_m + 1)
    xs, ys = x + i * d_m * np.cos(yaw), y + i * d_m * np.sin(yaw)
    h = hmap.at(xs, ys)
    miss = np.isnan(h)
    h[miss] = hmap.column_max(xs[miss])
    seen = ~np.isnan(h)
    if not seen.any():
        raise InputError("height sequence: the point cloud covers none of the samples around the robot")
    return np.interp(i, i[seen], h[seen])


class HistoryBuffer:
    """B_t = {s̃_{t−k+1:t}, u_{t−k+1:t}} (eq. 8), stored absolute, returned map-attached (x̃ = x − x_t)."""

    def __init__(self, k: int):
        self.k = k
        self.states: deque[np.ndarray] = deque(maxlen=k)
        self.inputs: deque[np.ndarray] = deque(maxlen=k)

    def push(self, state: np.ndarray, u: np.ndarray) -> None:
        if not self.states:  # pad the start with the first sample
            for _ in range(self.k - 1):
                self.states.append(state.copy())
                self.inputs.append(np.zeros(3))
        self.states.append(np.asarray(state, float).copy())
        self.inputs.append(np.asarray(u, float).copy())

    def map_attached(self, x_anchor: float) -> np.ndarray:
        """k × 8 rows [x̃, z, θ_p, θ_f, θ_r, v, ω_f, ω_r], oldest first."""
        s = np.array(self.states)
        s[:, 0] -= x_anchor
        return np.hstack([s, np.array(self.inputs)])


# --------------------------------------------------------------------------------------------- IMU
class ImuModel:
    """Specific force and angular rate in the chassis frame at the physics rate.

    Acceleration by finite differences of the chassis velocity; f = Rᵀ(a − g) reads +g on z at
    rest. White noise, then a first-order low-pass at ``lowpass_hz`` (contact spikes otherwise reach
    tens of m/s², unlike a real, band-limited MEMS sensor).
    """

    def __init__(self, spec: ImuSpec, dt: float, rng: np.random.Generator):
        self.dt, self.rng = dt, rng
        self.noise_std = np.array([spec.accel_noise_std] * 3 + [spec.gyro_noise_std] * 3)
        tau = 1.0 / (2 * np.pi * spec.lowpass_hz)
        self.alpha = dt / (dt + tau)
        self.prev_v: np.ndarray | None = None
        self.filtered: np.ndarray | None = None

    def sample(self, rot: np.ndarray, lin_vel: np.ndarray, ang_vel: np.ndarray) -> np.ndarray:
        """[ax, ay, az, wx, wy, wz] after this physics step (``rot``: chassis to world)."""
        acc_world = np.zeros(3) if self.prev_v is None else (lin_vel - self.prev_v) / self.dt
        self.prev_v = lin_vel
        raw = np.concatenate([rot.T @ (acc_world + np.array([0.0, 0.0, GRAVITY])), rot.T @ ang_vel])
        raw += self.rng.normal(0.0, self.noise_std)
        self.filtered = raw if self.filtered is None else self.filtered + self.alpha * (raw - self.filtered)
        return self.filtered.copy()
