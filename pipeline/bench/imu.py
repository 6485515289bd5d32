"""bench=imu: a 1-hour, 100 Hz log through the imu stage's path (target ≤ 10 s).

The hour is made of a real log (``imu.log``, BorealTC snow by default) repeated back to back on a
continuous time axis and written as CSV, so the reader, the time-base checks, the AHRS and the
integrator all see real signals at full length.
"""

import time
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig

from pipeline.imu.analysis import analyse
from pipeline.imu.readers import load
from pipeline.imu.views import log_signals, plot_residual_and_speed

Row = tuple[str, float | int | str, str]


def hour_long_csv(source: Path, opts: DictConfig, hours: float, rate_hz: float, path: Path) -> int:
    one = load(source, opts.format, opts)
    n = round(hours * 3600 * rate_hz)
    idx = np.arange(n) % len(one.t)
    frame = pd.DataFrame({"time": np.arange(n) / rate_hz,
                          **{f"a{ax}": one.accel[idx, i] for i, ax in enumerate("xyz")},
                          **{f"w{ax}": one.gyro[idx, i] for i, ax in enumerate("xyz")}})
    frame.to_csv(path, index=False)
    return n


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int], list[Row]]:
    b, opts = cfg.bench, cfg.imu
    log_path = out_dir / "hour_long_imu.csv"
    n = hour_long_csv(Path(opts.log), opts, float(b.hours), float(b.rate_hz), log_path)

    t0 = time.perf_counter()
    imu = load(log_path, "csv", {**opts, "reference": "none"})
    t1 = time.perf_counter()
    res = analyse(imu, opts)
    t2 = time.perf_counter()
    plot_residual_and_speed(imu, res, out_dir / "hour_long.png", float(opts.impact.threshold_g),
                            float(opts.smoothing_window_s))
    import rerun as rr

    rec = rr.RecordingStream("lgnmpc-bench")
    rec.save(out_dir / "hour_long.rrd")
    log_signals(rec, imu, res)
    rec.disconnect()
    t3 = time.perf_counter()
    log_path.unlink()  # 30 MB of repeated data; the source log is the record

    metrics = {"samples": n, "hours": float(b.hours), "impact_count": len(res.impacts),
               "wall_read_s": t1 - t0, "wall_analysis_s": t2 - t1, "wall_read_and_analysis_s": t2 - t0,
               "wall_outputs_s": t3 - t2, "wall_target_s": float(b.target_s),
               "wall_meets_target": bool(t2 - t0 <= float(b.target_s))}
    rows: list[Row] = [("samples", n, ""), ("read CSV + time base", t1 - t0, "s"), ("analysis", t2 - t1, "s"),
                       ("read + analysis", t2 - t0, f"s (target ≤ {b.target_s:g})"),
                       ("figure + .rrd", t3 - t2, "s")]
    return metrics, rows
