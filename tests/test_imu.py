"""IMU residual analysis on every real log in ../shared/data/imu/ (never replaced by synthetic data)."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

from pipeline import CONF_DIR
from pipeline.errors import InputError
from pipeline.imu.analysis import analyse, impact_events, moving_average, summary_metrics
from pipeline.imu.readers import G0, load, read_log, write_sim_log
from pipeline.tracking.rerun import entity_paths
from tests.conftest import error_lines, imu_logs, mlflow_runs, run_cli

LOGS = {
    "husky_flooring_01": "borealtc/FLOORING/imu_01.csv",
    "husky_flooring_02": "borealtc/FLOORING/imu_02.csv",
    "husky_snow_20": "borealtc/SNOW/imu_20.csv",
    "jackal_bag": "ros/jackal_test2.bag",
    "ouster_pcap": "ouster/OS-1-128_v2.3.0_1024x10_lb_n3.pcap",
    "ouster_csv": "ouster/ouster_imu_export_less_data.csv",
}


def real_log(name: str) -> Path:
    """One of the real logs (``LOGS``); without the shared folder, one line says where it was looked for."""
    return imu_logs() / LOGS[name]


WITH_REFERENCE = {"husky_flooring_01", "husky_flooring_02", "husky_snow_20", "jackal_bag"}


@pytest.fixture(scope="module")
def opts():
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose("config").imu


def analyse_file(path: Path, opts, fmt: str = "auto"):
    imu = load(path, fmt, opts)
    res = analyse(imu, opts)
    return imu, res, summary_metrics(imu, res)


def direct_accel(name: str) -> np.ndarray:
    """Accelerations in m/s² read without the project's readers, to check units and statistics."""
    path = real_log(name)
    if name.startswith("husky"):
        return pd.read_csv(path)[["ax", "ay", "az"]].to_numpy()
    if name == "ouster_csv":
        df = pd.read_csv(path, skipinitialspace=True, na_values=["None"])
        return df[["IMU_LinearAccX", "IMU_LinearAccY", "IMU_LinearAccZ"]].dropna().to_numpy()
    if name == "jackal_bag":
        from rosbags.highlevel import AnyReader

        with AnyReader([path]) as r:
            conns = [c for c in r.connections if c.topic == "/imu/data"]
            msgs = [r.deserialize(raw, c.msgtype).linear_acceleration for c, _, raw in r.messages(conns)]
        return np.array([(m.x, m.y, m.z) for m in msgs])
    data = path.read_bytes()  # Ouster pcap: 48-byte UDP payloads, accel in g at bytes 24..36
    return np.array([struct.unpack_from("<3f", data, i + 24) for i in _ouster_payload_offsets(data)]) * G0


def _ouster_payload_offsets(data: bytes) -> list[int]:
    offs, off = [], 24
    while off < len(data):
        incl = struct.unpack_from("<I", data, off + 8)[0]
        pkt = off + 16
        if incl == 14 + 20 + 8 + 48 and struct.unpack_from("!H", data, pkt + 14 + 20 + 2)[0] == 7503:
            offs.append(pkt + 14 + 20 + 8)
        off = pkt + incl
    return offs


@pytest.mark.parametrize("name", LOGS)
def test_real_log_units_statistics_and_bounded_speed(name, opts) -> None:
    imu, res, m = analyse_file(real_log(name), opts)
    acc = direct_accel(name)
    assert m["samples"] == len(acc)
    assert 9.0 < m["accel_norm_mean_ms2"] < 12.0, "accelerations must come out in m/s² (gravity ≈ 9.8)"
    assert np.abs(imu.gyro).max() < 10.0, "angular rates must come out in rad/s"
    r = np.linalg.norm(acc, axis=1) / G0 - 1
    assert m["residual_rms_g"] == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-9)
    assert m["residual_max_g"] == pytest.approx(np.abs(r).max(), rel=1e-9)
    assert m["residual_p99_g"] == pytest.approx(np.percentile(np.abs(r), 99), rel=1e-9)
    assert np.all(np.isfinite(res.speed)) and m["speed_max_ms"] < 3.0, "the speed estimate must stay bounded"
    if name in WITH_REFERENCE:
        assert np.isfinite(m["speed_rmse_vs_reference_ms"])
    else:
        assert "speed_rmse_vs_reference_ms" not in m


def test_bursty_receive_stamps_are_restamped(opts) -> None:
    _, _, m = analyse_file(real_log("ouster_csv"), opts)
    assert m["timebase_bursty"] is True
    assert m["dropped_rows"] == 72  # GNSS rows carry None in every IMU field
    assert m["rate_hz"] == pytest.approx(100.0, rel=0.01)


def test_timebase_faults_are_repaired_and_counted(tmp_path, opts) -> None:
    df = pd.read_csv(real_log("husky_flooring_01"))
    df = pd.concat([df.iloc[:500], df.iloc[[499, 499]], df.iloc[700:]])  # 2 duplicates, a 2 s gap
    df.iloc[[800, 801]] = df.iloc[[801, 800]].to_numpy()  # one swapped pair: non-monotonic
    df.to_csv(tmp_path / "faulty.csv", index=False)
    imu, _, m = analyse_file(tmp_path / "faulty.csv", opts)
    assert (m["timebase_duplicates"], m["timebase_gaps"], m["timebase_nonmonotonic"]) == (2, 1, 1)
    assert m["timebase_max_gap_s"] == pytest.approx(2.01, abs=1e-6)
    assert np.all(np.diff(imu.t) > 0)


def test_header_units_and_vendor_column_names(tmp_path, opts) -> None:
    df = pd.read_csv(real_log("husky_flooring_01"))
    vendor = pd.DataFrame({"Time (s)": df.time,
                           **{f"Accelerometer {a.upper()} (g)": df[f"a{a}"] / G0 for a in "xyz"},
                           **{f"Gyroscope {a.upper()} (deg/s)": np.degrees(df[f"w{a}"]) for a in "xyz"}})
    vendor.to_csv(tmp_path / "vendor.csv", index=False)
    _, _, m_vendor = analyse_file(tmp_path / "vendor.csv", opts)
    _, _, m_orig = analyse_file(real_log("husky_flooring_01"), opts)
    assert m_vendor["accel_units"] == "g (header)" and m_vendor["gyro_units"] == "deg/s (header)"
    for k in ("accel_norm_mean_ms2", "residual_rms_g", "impact_count", "max_abs_pitch_deg"):
        assert m_vendor[k] == pytest.approx(m_orig[k], rel=1e-6)


def test_accel_in_g_without_units_is_an_error(tmp_path, opts) -> None:
    df = pd.read_csv(real_log("husky_flooring_01"))
    df[["ax", "ay", "az"]] /= G0
    df.to_csv(tmp_path / "in_g.csv", index=False)
    with pytest.raises(InputError, match=r"imu\.units\.accel=g"):
        read_log(tmp_path / "in_g.csv", "auto", opts)


def test_nan_rows_are_skipped_and_counted(tmp_path, opts) -> None:
    df = pd.read_csv(real_log("husky_flooring_01"))
    df.loc[[10, 20, 30], "ay"] = np.nan
    df["wz"] = df["wz"].astype(object)
    df.loc[40, "wz"] = "None"  # how mixed-sensor exports mark an absent field
    df.to_csv(tmp_path / "nan.csv", index=False)
    _, _, m = analyse_file(tmp_path / "nan.csv", opts)
    assert m["dropped_rows"] == 4 and m["samples"] == len(df) - 4


def test_sim_log_round_trip(tmp_path, opts) -> None:
    src = read_log(real_log("husky_snow_20"), "auto", opts)
    ref_speed = np.interp(src.t, src.reference.t, src.reference.speed)
    write_sim_log(tmp_path / "episode_imu.npz", src.t, src.accel, src.gyro, ref_speed)
    _, _, m_sim = analyse_file(tmp_path / "episode_imu.npz", opts)
    _, _, m_csv = analyse_file(real_log("husky_snow_20"), opts)
    assert m_sim["format"] == "sim"
    for k in ("residual_rms_g", "impact_count", "speed_mean_ms", "speed_rmse_vs_reference_ms"):
        assert m_sim[k] == pytest.approx(m_csv[k], rel=1e-6)


def test_moving_average_and_impacts_by_hand() -> None:
    t = np.arange(10) * 0.1
    x = np.array([0, 0, 0, 3, 0, 0, 0, 0, 0, 0], float)
    # window 0.2 s centred: neighbours within ±0.1 s (3 samples inside, 2 at the ends)
    np.testing.assert_allclose(moving_average(t, x, 0.2)[2:5], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(moving_average(t, x, 0.2)[[0, 9]], [0.0, 0.0])
    smoothed = np.array([0, 1, 1, 0, 0, 0, 1, 0, 0, 0], float)
    raw = np.array([0, 2, 5, 0, 0, 0, 3, 0, 0, 0], float)
    np.testing.assert_allclose(impact_events(t, smoothed, raw, 0.5, 0.2), [(0.1, 0.2, 5.0), (0.6, 0.6, 3.0)])
    np.testing.assert_allclose(impact_events(t, smoothed, raw, 0.5, 0.5), [(0.1, 0.6, 5.0)])  # 0.4 s apart


# --------------------------------------------------------------------------- the stage, end to end
def test_stage_outputs_figure_rrd_mlflow(tmp_path, mlflow_db) -> None:
    out = tmp_path / "out"
    proc = run_cli("stage=imu", f"imu.log={real_log('husky_snow_20')}", mlflow_uri=mlflow_db, out_dir=out)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    required = ["duration_s", "rate_hz", "samples", "accel_norm_mean_ms2", "residual_rms_g", "residual_p99_g",
                "residual_max_g", "residual_smoothed_rms_g", "residual_smoothed_max_g", "impact_count",
                "speed_mean_ms", "speed_max_ms", "speed_rmse_vs_reference_ms"]
    assert set(required) <= set(m)
    assert m["impact_count"] > 0  # hard impacts on snow
    assert (out / "imu_residual_speed.png").stat().st_size > 10_000
    rrd = out / "imu.rrd"
    verify = subprocess.run([Path(sys.executable).parent / "rerun", "rrd", "verify", str(rrd)], capture_output=True)
    assert verify.returncode == 0
    assert {"/imu/residual/raw", "/imu/residual/smoothed", "/imu/speed/estimate", "/imu/speed/reference"} \
        <= entity_paths(rrd)
    [run] = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(out)]
    assert run.info.status == "FINISHED"
    assert run.data.metrics["residual_rms_g"] == pytest.approx(m["residual_rms_g"])
    assert run.data.tags["rerun.imu"] == str(rrd)


def test_multirun_over_logs_gives_one_table(tmp_path, mlflow_db) -> None:
    logs = ",".join(str(real_log(n)) for n in ("husky_flooring_01", "jackal_bag"))
    proc = run_cli("-m", "stage=imu", f"imu.log={logs}", f"hydra.sweep.dir={tmp_path}", mlflow_uri=mlflow_db)
    assert proc.returncode == 0, proc.stderr
    table = pd.read_csv(tmp_path / "summary.csv")
    assert list(table["log"]) == ["imu_01.csv", "jackal_test2.bag"]
    assert list(table["format"]) == ["csv", "rosbag"]
    assert (tmp_path / "summary.md").read_text().count("\n") == 4


def test_same_log_same_metrics(tmp_path, mlflow_db) -> None:
    from pipeline.results import deterministic_part, read_metrics

    for d in ("a", "b"):
        proc = run_cli("stage=imu", f"imu.log={real_log('ouster_csv')}", mlflow_uri=mlflow_db,
                       out_dir=tmp_path / d)
        assert proc.returncode == 0, proc.stderr
    assert deterministic_part(read_metrics(tmp_path / "a")) == deterministic_part(read_metrics(tmp_path / "b"))


# ------------------------------------------------------------------------------------- bad input
def _bag_without_imu(path: Path) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    String = store.types["std_msgs/msg/String"]
    with Writer(path) as w:
        conn = w.add_connection("/chatter", String.__msgtype__, typestore=store)
        w.write(conn, 1_000_000_000, store.serialize_ros1(String(data="no imu here"), String.__msgtype__))
    return path


@pytest.mark.parametrize(
    ("make", "fmt", "names"),
    [
        (lambda d: (d / "garbage.bag").write_bytes(b"\x00\x01 not a bag") and d / "garbage.bag", "auto",
         "not a readable"),
        (lambda d: (d / "log.xyz").write_text("time,ax\n") and d / "log.xyz", "auto", "imu.format"),
        (lambda d: d / "missing.csv", "auto", "does not exist"),
        (lambda d: (d / "log.csv").write_text("time,ax,ay,az,wx,wy,wz\n0,0,0,9.8,0,0,0\n") and d / "log.csv", "auto",
         "at least 2"),
        (lambda d: _bag_without_imu(d / "chatter.bag"), "auto", "sensor_msgs/msg/Imu"),
        (lambda d: real_log("husky_flooring_01"), "nope", "imu.format='nope'"),
        (lambda d: (d / "cols.csv").write_text("stamp,foo\n0,1\n1,2\n") and d / "cols.csv", "auto", "imu.columns"),
    ],
    ids=["unreadable", "unknown_suffix", "missing", "one_sample", "bag_without_imu", "unknown_format", "no_columns"],
)
def test_bad_logs_are_one_line_errors(tmp_path, opts, make, fmt, names) -> None:
    with pytest.raises(InputError) as err:
        load(make(tmp_path), fmt, opts)
    assert names in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("stage", ["imu", "all"])
def test_without_the_shared_folder_the_default_log_is_one_line_before_any_stage_runs(tmp_path, stage) -> None:
    """``stage=imu`` and ``stage=all`` read a real log of ``../shared`` by default: without that folder, the job
    check says where it looked and how to point elsewhere; a log of one's own needs no shared folder."""
    from pipeline.stages import check_job

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        cfg = compose("config", overrides=[f"stage={stage}", f"paths.shared={tmp_path / 'none'}"])
        own = compose("config", overrides=[f"stage={stage}", f"paths.shared={tmp_path / 'none'}",
                                           f"imu.log={tmp_path / 'mine.csv'}"])
    with pytest.raises(InputError, match=rf"^imu\.log: {tmp_path}/none/data/imu/\S+ does not exist: it is in the "
                                         rf"shared data folder paths\.shared={tmp_path}/none, which is missing; .*"
                                         r"set PIPELINE_SHARED to it, or give imu\.log=<a log>$"):
        check_job(cfg)
    check_job(own)


def test_a_bad_log_ends_the_cli_in_one_line_and_leaves_no_run_running(tmp_path, mlflow_db) -> None:
    """The family above, through the CLI: one of them, as the user meets it."""
    proc = run_cli("stage=imu", f"imu.log={tmp_path / 'missing.csv'}", mlflow_uri=mlflow_db, out_dir=tmp_path / "out")
    assert proc.returncode == 2, proc.stderr
    [line] = error_lines(proc)
    assert "does not exist" in line
    assert not [r for r in mlflow_runs(mlflow_db) if r.info.status == "RUNNING"]
