"""Acceleration-magnitude residual, impacts, attitude and IMU-integrated speed (paper Sec. V-F).

- Residual (Fig. 8, upper): r = ‖a‖₂ / g₀ − 1 in g, raw (no calibration), and smoothed by a centred
  moving average over ``smoothing_window_s`` (0.5 s in the paper) — a time-based window, so
  irregular stamps are averaged over the right span.
- Impacts: intervals where the smoothed residual exceeds ``impact.threshold_g``, merged when closer
  than ``impact.min_separation_s``; each event's peak is the largest raw |r| inside it.
- Speed (Fig. 8, lower): attitude from the Madgwick-type AHRS of ``imufusion`` (gyro + gravity
  direction, accelerometer rejected during shocks), gravity removed in the world frame, integrated
  to a velocity. Plain integration drifts within seconds on every real log, so three drift
  handlers are applied: (1) zero-velocity updates — where ‖a‖ is steady and ‖ω‖ small over
  ``zupt_window_s`` the robot is at rest, the velocity is reset to 0; (2) at rest, the world-frame
  acceleration is the bias, tracked by an exponential average and subtracted while moving;
  (3) a leak: v ← v·exp(−dt/τ), a first-order high-pass that bounds the speed by τ·max‖a_lin‖ and
  forgets bias drift, at the price of under-reading a long constant speed; (4) shock rejection —
  samples whose |r| exceeds ``shock_reject_g`` (a clipped or ringing accelerometer during an
  impact) are not integrated, the velocity is held. The result is, as in
  the paper, a qualitative motion indicator; the error against a reference speed says how far.
"""

from collections.abc import Mapping
from dataclasses import dataclass

import imufusion
import numpy as np

from pipeline.imu.log import ImuLog
from pipeline.imu.readers import G0


@dataclass
class ImuAnalysis:
    residual: np.ndarray           # g
    residual_smoothed: np.ndarray  # g
    impacts: list[tuple[float, float, float]]  # (start s, end s, peak |r| g)
    roll: np.ndarray               # rad
    pitch: np.ndarray              # rad
    stationary: np.ndarray         # bool
    speed: np.ndarray              # m/s
    reference_on_imu: np.ndarray | None  # reference speed interpolated on the IMU time axis


def moving_average(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Centred mean of x over |t_j − t_i| ≤ window_s/2 (O(N) with a cumulative sum).

    Edges get 1 ns of slack so samples exactly on the window edge count despite float rounding.
    """
    c = np.concatenate([[0.0], np.cumsum(x)])
    half = window_s / 2 + 1e-9
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")
    return (c[hi] - c[lo]) / (hi - lo)


def moving_std(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    m = moving_average(t, x, window_s)
    return np.sqrt(np.maximum(moving_average(t, x * x, window_s) - m * m, 0.0))


def impact_events(t: np.ndarray, smoothed: np.ndarray, raw: np.ndarray, threshold: float,
                  min_separation: float) -> list[tuple[float, float, float]]:
    above = np.concatenate([[False], smoothed > threshold, [False]])
    starts = np.flatnonzero(~above[:-1] & above[1:])
    ends = np.flatnonzero(above[:-1] & ~above[1:])  # exclusive
    merged: list[list[int]] = []
    for s, e in zip(starts, ends, strict=True):
        if merged and t[s] - t[merged[-1][1] - 1] < min_separation:
            merged[-1][1] = e
        else:
            merged.append([s, e])
    return [(float(t[s]), float(t[e - 1]), float(np.abs(raw[s:e]).max())) for s, e in merged]


def attitude_and_linear_acceleration(imu: ImuLog, gain: float, rejection_deg: float
                                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, world-frame acceleration without gravity in m/s²) from the AHRS."""
    dt = np.diff(imu.t, prepend=imu.t[0] - np.median(np.diff(imu.t)))
    rate = 1.0 / float(np.median(np.diff(imu.t)))
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(imufusion.AhrsSettings(
        sample_rate=rate, convention=imufusion.CONVENTION_NWU, gain=gain, gyroscope_range=2000.0,
        acceleration_rejection=rejection_deg, magnetic_rejection=0.0, rejection_timeout=int(5 * rate)))
    gyro_dps = np.degrees(imu.gyro)
    acc_g = imu.accel / G0
    n = len(imu.t)
    quat = np.empty((n, 4))
    lin = np.empty((n, 3))
    for k in range(n):
        ahrs.set_sample_period(float(dt[k]))
        ahrs.update_no_magnetometer(gyro_dps[k], acc_g[k])
        quat[k] = ahrs.get_quaternion()
        lin[k] = ahrs.get_earth_acceleration()
    w, x, y, z = quat.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch, lin * G0


def integrate_speed(t: np.ndarray, lin_acc: np.ndarray, stationary: np.ndarray, shock: np.ndarray,
                    leak_tau_s: float, bias_alpha: float) -> np.ndarray:
    """Speed magnitude with zero-velocity resets, bias tracking, a leak and shock rejection (module doc)."""
    dt = np.diff(t, prepend=t[0])
    decay = np.exp(-dt / leak_tau_s) if np.isfinite(leak_tau_s) else np.ones_like(dt)
    v = np.zeros(3)
    bias = np.zeros(3)
    speed = np.empty(len(t))
    for k in range(len(t)):
        if stationary[k]:
            bias += bias_alpha * (lin_acc[k] - bias)
            v[:] = 0.0
        elif shock[k]:
            v *= decay[k]
        else:
            v = (v + (lin_acc[k] - bias) * dt[k]) * decay[k]
        speed[k] = np.sqrt(v @ v)
    return speed


def analyse(imu: ImuLog, cfg: Mapping) -> ImuAnalysis:
    g0 = float(cfg["g0"])
    norm = np.linalg.norm(imu.accel, axis=1)
    residual = norm / g0 - 1.0
    smoothed = moving_average(imu.t, residual, float(cfg["smoothing_window_s"]))
    imp = cfg["impact"]
    impacts = impact_events(imu.t, smoothed, residual, float(imp["threshold_g"]), float(imp["min_separation_s"]))
    sp = cfg["speed"]
    roll, pitch, lin = attitude_and_linear_acceleration(imu, float(cfg["ahrs"]["gain"]),
                                                        float(cfg["ahrs"]["acceleration_rejection_deg"]))
    win = float(sp["zupt_window_s"])
    gyro_norm = np.linalg.norm(imu.gyro, axis=1)
    stationary = ((moving_std(imu.t, norm, win) < float(sp["zupt_accel_std_g"]) * g0)
                  & (moving_average(imu.t, gyro_norm, win) < np.radians(float(sp["zupt_gyro_dps"]))))
    shock = np.abs(residual) > float(sp["shock_reject_g"])
    speed = integrate_speed(imu.t, lin, stationary, shock, float(sp["leak_tau_s"]), float(sp["bias_alpha"]))
    ref = None
    if imu.reference is not None:
        ref = np.interp(imu.t, imu.reference.t, imu.reference.speed, left=np.nan, right=np.nan)
    return ImuAnalysis(residual, smoothed, impacts, roll, pitch, stationary, speed, ref)


def summary_metrics(imu: ImuLog, res: ImuAnalysis) -> dict[str, float | int | bool | str]:
    duration = float(imu.t[-1] - imu.t[0])
    m: dict[str, float | int | bool | str] = {
        "format": imu.format,
        "accel_units": imu.units["accel"],
        "gyro_units": imu.units["gyro"],
        "time_units": imu.units["time"],
        "samples": len(imu.t),
        "dropped_rows": imu.dropped_rows,
        "truncated_bytes": imu.truncated_bytes,
        "duration_s": duration,
        "rate_hz": (len(imu.t) - 1) / duration,
        "accel_norm_mean_ms2": float(np.linalg.norm(imu.accel, axis=1).mean()),
        "residual_mean_g": float(res.residual.mean()),
        "residual_rms_g": float(np.sqrt(np.mean(res.residual**2))),
        "residual_p99_g": float(np.percentile(np.abs(res.residual), 99)),
        "residual_max_g": float(np.abs(res.residual).max()),
        "residual_smoothed_rms_g": float(np.sqrt(np.mean(res.residual_smoothed**2))),
        "residual_smoothed_max_g": float(np.abs(res.residual_smoothed).max()),
        "impact_count": len(res.impacts),
        "impact_peak_max_g": max((p for _, _, p in res.impacts), default=0.0),
        "max_abs_roll_deg": float(np.degrees(np.abs(res.roll).max())),
        "max_abs_pitch_deg": float(np.degrees(np.abs(res.pitch).max())),
        "stationary_fraction": float(res.stationary.mean()),
        "speed_mean_ms": float(res.speed.mean()),
        "speed_max_ms": float(res.speed.max()),
        **imu.timebase,
    }
    if res.reference_on_imu is not None:
        ok = np.isfinite(res.reference_on_imu)
        if ok.any():
            err = res.speed[ok] - res.reference_on_imu[ok]
            m["reference_source"] = imu.reference.source
            m["reference_speed_mean_ms"] = float(res.reference_on_imu[ok].mean())
            m["speed_rmse_vs_reference_ms"] = float(np.sqrt(np.mean(err**2)))
            m["speed_bias_vs_reference_ms"] = float(err.mean())
    return m
