"""What a person looks at: the paper's Fig. 8 panel as PNG, and the signals in a Rerun recording."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.imu.analysis import ImuAnalysis
from pipeline.imu.log import ImuLog

LOG_TIME = "imu_time"  # seconds from the first sample (Rerun reserves log_time)


def plot_residual_and_speed(imu: ImuLog, res: ImuAnalysis, path: Path, threshold_g: float,
                            window_s: float) -> Path:
    """Upper: raw and smoothed ‖a‖/g₀ − 1 with impacts; lower: IMU speed (and reference)."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True, constrained_layout=True)
    ax1.plot(imu.t, res.residual, color="#e8a0a0", lw=0.6, label="raw")
    ax1.plot(imu.t, res.residual_smoothed, color="#c00000", lw=1.4, label=f"smoothed ({window_s:g} s)")
    ax1.axhline(threshold_g, color="k", lw=0.8, ls=":", label=f"impact threshold {threshold_g:g} g")
    for start, end, _ in res.impacts:
        ax1.axvspan(start, max(end, start + 0.05), color="orange", alpha=0.25, lw=0)
    ax1.set_ylabel("‖a‖₂/g₀ − 1 (g)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title(f"{Path(imu.source).name} — {imu.format}, {len(imu.t)} samples, {len(res.impacts)} impacts")
    ax2.plot(imu.t, res.speed, color="#1f5fbf", lw=1.2, label="IMU-integrated speed (qualitative)")
    if res.reference_on_imu is not None:
        ax2.plot(imu.t, res.reference_on_imu, color="k", lw=1.0, ls="--", label=imu.reference.source)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("speed (m/s)")
    ax2.legend(loc="upper right", fontsize=8)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def rerun_views() -> list[rrb.View]:
    return [rrb.TimeSeriesView(origin="/imu/residual", name="residual (g)"),
            rrb.TimeSeriesView(origin="/imu/speed", name="speed (m/s)"),
            rrb.TimeSeriesView(origin="/imu/accel", name="specific force (m/s²)"),
            rrb.TimeSeriesView(origin="/imu/attitude", name="roll / pitch (rad)")]


def log_signals(rec: rr.RecordingStream, imu: ImuLog, res: ImuAnalysis) -> None:
    """Columns, not per-sample calls: an hour at 100 Hz is sent in a handful of chunks."""
    times = [rr.TimeColumn(LOG_TIME, duration=imu.t)]
    series = {
        "imu/residual/raw": res.residual, "imu/residual/smoothed": res.residual_smoothed,
        "imu/speed/estimate": res.speed, "imu/attitude/roll": res.roll, "imu/attitude/pitch": res.pitch,
        **{f"imu/accel/{ax}": imu.accel[:, i] for i, ax in enumerate("xyz")},
        **{f"imu/gyro/{ax}": imu.gyro[:, i] for i, ax in enumerate("xyz")},
    }
    if res.reference_on_imu is not None:
        ok = np.isfinite(res.reference_on_imu)
        rec.send_columns("imu/speed/reference", indexes=[rr.TimeColumn(LOG_TIME, duration=imu.t[ok])],
                         columns=rr.Scalars.columns(scalars=res.reference_on_imu[ok]))
    for entity, values in series.items():
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
    for start, _, peak in res.impacts:
        rec.set_time(LOG_TIME, duration=start)
        rec.log("imu/events/impact", rr.TextLog(f"impact, peak |r| = {peak:.2f} g", level="WARN"))
