"""The in-memory IMU log every reader produces, and its time-base checks.

Conventions: ``t`` in seconds from the first sample; ``accel`` is the specific force in the sensor
frame in m/s² (gravity included: a resting IMU reads +g upward); ``gyro`` in rad/s. Readers convert
units and say how they decided (``units``); nothing downstream guesses units.
"""

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class SpeedReference:
    """A reference speed magnitude (m/s) from wheel odometry, odometry messages or the simulator."""

    t: np.ndarray
    speed: np.ndarray
    source: str


MAX_ACCEL, MAX_GYRO = 1e4, 1e3  # m/s² (~1000 g), rad/s: no IMU measures beyond these


@dataclass
class ImuLog:
    t: np.ndarray       # s; raw stamps from a reader, from 0 after clean_timebase
    accel: np.ndarray
    gyro: np.ndarray
    source: str
    format: str
    units: dict[str, str]
    dropped_rows: int = 0
    reference: SpeedReference | None = None
    timebase: dict[str, float | int | bool] = field(default_factory=dict)
    truncated_bytes: int = 0  # a capture cut off inside a record: the partial record's bytes, ignored

    def __post_init__(self) -> None:
        n = len(self.t)
        for name, arr in (("accel", self.accel), ("gyro", self.gyro)):
            if arr.shape != (n, 3):
                raise InputError(f"{self.source}: {name} has shape {arr.shape}, expected ({n}, 3)")
        if n < 2:
            raise InputError(f"{self.source}: {n} valid IMU sample(s); at least 2 are needed for an analysis")
        bad = ~(np.isfinite(self.t) & np.isfinite(self.accel).all(1) & np.isfinite(self.gyro).all(1))
        if bad.any():
            raise InputError(f"{self.source}: {int(bad.sum())} samples hold NaN/inf after reading")
        wild = (np.abs(self.accel) > MAX_ACCEL).any(1) | (np.abs(self.gyro) > MAX_GYRO).any(1)
        if wild.any():
            raise InputError(f"{self.source}: {int(wild.sum())} samples beyond any IMU's range (|a| > {MAX_ACCEL:g} "
                             f"m/s² or |ω| > {MAX_GYRO:g} rad/s; max |a| {np.abs(self.accel).max():.3g}): check the "
                             "log and its units (imu.units)")


@dataclass(frozen=True)
class TimebasePolicy:
    gap_factor: float = 10.0      # dt > gap_factor × nominal period counts as a gap
    burst_ratio: float = 0.5      # median dt < burst_ratio × mean dt: samples arrive in bursts


def clean_timebase(imu: ImuLog, policy: TimebasePolicy) -> ImuLog:
    """Order, de-duplicate and (for bursty receive stamps) re-stamp; shift time to start at 0.

    Readers return raw stamps; this is the one place they are repaired, and the report says what
    was done. Bursty stamps — many samples a few µs apart, then a long pause, as when a driver
    batches messages — are replaced, per gap-free segment, by evenly spaced stamps over the same
    span (the sensor samples at a fixed rate; the receive times do not tell when).
    """
    raw_t = imu.t
    order = np.argsort(raw_t, kind="stable")
    nonmonotonic = int(np.sum(np.diff(raw_t) < 0))
    t = raw_t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    duplicates = int((~keep).sum())
    order, t = order[keep], t[keep]
    if len(t) < 2:
        raise InputError(f"{imu.source}: fewer than 2 distinct time stamps")
    dt = np.diff(t)
    bursty = bool(np.median(dt) < policy.burst_ratio * dt.mean())
    nominal = dt.mean() if bursty else float(np.median(dt))
    gaps = dt > policy.gap_factor * nominal
    if bursty:
        t = t.copy()
        bounds = np.concatenate([[0], np.flatnonzero(gaps) + 1, [len(t)]])
        for a, b in itertools.pairwise(bounds):
            if b - a > 1:
                t[a:b] = np.linspace(t[a], t[b - 1], b - a)
    report: dict[str, float | int | bool] = {
        "timebase_nonmonotonic": nonmonotonic,
        "timebase_duplicates": duplicates,
        "timebase_gaps": int(gaps.sum()),
        "timebase_max_gap_s": float(dt[gaps].max()) if gaps.any() else 0.0,
        "timebase_bursty": bursty,
    }
    for key, what in (("timebase_nonmonotonic", "non-monotonic steps (sorted)"),
                      ("timebase_duplicates", "duplicate stamps (dropped)"), ("timebase_gaps", "gaps")):
        if report[key]:
            log.warning("%s: %d %s", imu.source, report[key], what)
    if bursty:
        log.warning("%s: bursty receive time stamps; re-stamped evenly per gap-free segment", imu.source)
    t0 = t[0]
    ref = imu.reference
    if ref is not None:
        ref = SpeedReference(ref.t - t0, ref.speed, ref.source)
    return ImuLog(t - t0, imu.accel[order], imu.gyro[order], imu.source, imu.format, imu.units,
                  imu.dropped_rows, ref, report, imu.truncated_bytes)
