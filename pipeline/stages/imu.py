"""Stage ``imu``: real-log IMU residual analysis (paper Sec. V-F, Fig. 8).

``python -m pipeline stage=imu imu.log=<path> [imu.format=auto|csv|rosbag|ouster_pcap|sim]``
Read → repair the time base → residual, impacts, attitude, speed → figure, recording, metrics.
"""

import csv
import time
from pathlib import Path

from omegaconf import DictConfig

from pipeline.imu.analysis import analyse, summary_metrics
from pipeline.imu.readers import load
from pipeline.imu.views import log_signals, plot_residual_and_speed, rerun_views
from pipeline.results import Scalar, atomic_path
from pipeline.tracking.mlflow import MlflowRun
from pipeline.tracking.rerun import recording


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    opts = cfg.imu
    t_start = time.perf_counter()
    imu = load(Path(opts.log), opts.format, opts)
    result = analyse(imu, opts)
    wall_analysis = time.perf_counter() - t_start

    figure = plot_residual_and_speed(imu, result, out_dir / "imu_residual_speed.png",
                                     float(opts.impact.threshold_g), float(opts.smoothing_window_s))
    run.log_artifact(figure, "figures")
    with atomic_path(out_dir / "impacts.csv") as tmp, tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["start_s", "end_s", "peak_abs_residual_g"])
        w.writerows(result.impacts)
    with recording(out_dir, "imu", str(cfg.tracking.rerun.app_id), run, views=rerun_views()) as rec:
        log_signals(rec, imu, result)
    return {"log": Path(opts.log).name, **summary_metrics(imu, result), "wall_analysis_s": wall_analysis}
