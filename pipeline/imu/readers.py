"""Readers: CSV exports, ROS 1/2 bags and MCAP, Ouster pcap, and the simulator's own IMU logs.

Each returns an ``ImuLog`` with raw time stamps (seconds), accelerations in m/s² and angular rates
in rad/s, recording in ``units`` how each unit was decided (header, config, packet format,
message type). A unit that cannot be decided from the data is never guessed silently.
"""

import json
import logging
import re
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import InputError, first_line
from pipeline.imu.log import ImuLog, SpeedReference, TimebasePolicy, clean_timebase

if TYPE_CHECKING:  # pandas is imported by the CSV readers only: an episode writing its sim log needs none of it
    import pandas as pd

log = logging.getLogger(__name__)

G0 = 9.80665
FORMATS = ("csv", "rosbag", "ouster_pcap", "sim")

ACCEL_SCALE = {"m/s^2": 1.0, "g": G0}
GYRO_SCALE = {"rad/s": 1.0, "deg/s": np.pi / 180.0}
TIME_SCALE = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_UNIT_ALIASES = {
    "g": "g", "gs": "g", "m/s^2": "m/s^2", "m/s2": "m/s^2", "m/s²": "m/s^2", "mps2": "m/s^2", "ms2": "m/s^2",
    "rad/s": "rad/s", "rads": "rad/s", "deg/s": "deg/s", "dps": "deg/s", "°/s": "deg/s", "degs": "deg/s",
    "s": "s", "sec": "s", "ms": "ms", "us": "us", "µs": "us", "ns": "ns",
}


def detect_format(path: Path) -> str:
    if path.is_dir() and (path / "metadata.yaml").exists():
        return "rosbag"
    suffix = path.suffix.lower()
    by_suffix = {".csv": "csv", ".txt": "csv", ".bag": "rosbag", ".mcap": "rosbag", ".db3": "rosbag",
                 ".pcap": "ouster_pcap", ".npz": "sim"}
    if suffix not in by_suffix:
        raise InputError(f"{path}: cannot tell the log format from '{suffix or path.name}'; "
                         f"set imu.format to one of {', '.join(FORMATS)}")
    return by_suffix[suffix]


def read_log(path: Path, fmt: str, opts: Mapping) -> ImuLog:
    """Dispatch on ``fmt`` (``auto`` detects from the path); ``opts`` is the ``imu`` config node."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"imu.log: {path} does not exist")
    fmt = detect_format(path) if fmt == "auto" else fmt
    readers = {"csv": read_csv, "rosbag": read_rosbag, "ouster_pcap": read_ouster_pcap, "sim": read_sim}
    if fmt not in readers:
        raise InputError(f"imu.format={fmt!r} is unknown; use auto or one of {', '.join(FORMATS)}")
    if path.is_file():
        check_size(path, float(opts.get("max_log_mb", 2048)))
    return readers[fmt](path, opts)


def check_size(path: Path, max_mb: float) -> None:
    """Refuse, before reading, a log larger than ``imu.max_log_mb`` (a reader holds it in memory several
    times over: a 1 GB file took 10 GB) and one that is empty or NUL bytes where it starts (a sparse or
    truncated copy; every format here starts with a header)."""
    size = path.stat().st_size
    if size > max_mb * 2**20:
        raise InputError(f"imu.log: {path} is {size / 2**20:.0f} MB, more than imu.max_log_mb={max_mb:g}; cut it "
                         "to the stretch to analyse, or raise the limit if the memory is there")
    with path.open("rb") as f:
        head = f.read(4096)
    if not head.strip(b"\0"):
        raise InputError(f"imu.log: {path} holds no data where it starts ({'empty' if not head else 'NUL bytes'}: "
                         "a sparse or truncated copy?)")


def load(path: Path, fmt: str, opts: Mapping) -> ImuLog:
    """``read_log`` then ``clean_timebase`` with the policy in ``opts.timebase``: what analyses consume."""
    return clean_timebase(read_log(path, fmt, opts), TimebasePolicy(**opts["timebase"]))


# --------------------------------------------------------------------------------------------- CSV
SEPARATORS = (",", ";", "\t")


def separator(path: Path) -> str:
    """The header line's field separator: a comma, or a semicolon (with decimal commas, as spreadsheets in
    many locales write it) or a tab where the header has more of those than commas."""
    with path.open(encoding="utf-8", errors="replace") as f:
        header = f.readline()
    return max(SEPARATORS, key=lambda c: (header.count(c), c == ","))


def _normalise(name: str) -> str:
    return re.sub(r"[^a-z0-9%]", "", re.sub(r"[\(\[].*?[\)\]]", "", name.lower()))


def _header_unit(name: str) -> str | None:
    m = re.search(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]", name)
    return _UNIT_ALIASES.get(m.group(1).lower().replace(" ", "")) if m else None


_AXIS_PATTERNS = {
    "accel": (r"a([xyz])", r"(?:linearacceleration|acceleration|accelerometer|linearacc|accel|acc)([xyz])$"),
    "gyro": (r"w([xyz])", r"(?:angularvelocity|angvel|gyroscope|gyro|omega)([xyz])$"),
}
_TIME_NAMES = ("time", "t", "timestamp", "stamp", "%time", "headerstamp", "fieldheaderstamp", "sec", "secs")


def detect_columns(columns: list[str]) -> dict[str, str]:
    """Map time, ax..az, wx..wz to the CSV's column names (common ROS/vendor/dataset namings)."""
    found: dict[str, list[str]] = {}
    for col in columns:
        n = _normalise(col)
        for kind, (bare, suffixed) in _AXIS_PATTERNS.items():
            m = re.fullmatch(bare, n) or re.search(suffixed, n)
            if m:
                found.setdefault(f"{'a' if kind == 'accel' else 'w'}{m.group(1)}", []).append(col)
        if n in _TIME_NAMES:
            found.setdefault("time", []).append(col)
    if "time" not in found:
        found["time"] = [c for c in columns if "time" in c.lower() or "stamp" in c.lower()][:1]
    mapping: dict[str, str] = {}
    for key in ("time", "ax", "ay", "az", "wx", "wy", "wz"):
        cands = found.get(key, [])
        if len(cands) != 1:
            what = "no column" if not cands else f"several columns ({', '.join(cands)})"
            raise InputError(f"CSV column for '{key}': {what} among [{', '.join(columns)}]; "
                             f"set imu.columns.{key}")
        mapping[key] = cands[0]
    return mapping


def _unit(kind: str, configured: str, header: str | None, table: Mapping[str, float], default: str,
          source: str) -> tuple[str, str]:
    """(unit, how it was decided): config beats header beats the SI default."""
    if configured != "auto":
        if configured not in table:
            raise InputError(f"imu.units.{kind}={configured!r}; use auto or one of {', '.join(table)}")
        return configured, "config"
    if header is not None:
        if header not in table:
            raise InputError(f"{source}: header unit '{header}' is not a {kind} unit ({', '.join(table)})")
        return header, "header"
    return default, "default"


def _parse_time(values: "pd.Series", unit_cfg: str, header: str | None, source: str) -> tuple[np.ndarray, str]:
    import pandas as pd

    text = values.astype(str)
    ros = text.str.extract(r"Time\[(\d+)\]", expand=False)
    if ros.notna().any():  # rospy.Time[ns] as written by rqt_bag / bag_to_csv exports
        return pd.to_numeric(ros, errors="coerce").to_numpy(dtype=float) * 1e-9, "ns (rospy.Time)"
    raw = pd.to_numeric(values, errors="coerce").to_numpy(dtype=float)
    unit, how = _unit("time", unit_cfg, header, TIME_SCALE, "s", source)
    if how == "default":  # epoch stamps: magnitude tells s / ms / µs / ns apart
        mag = np.nanmedian(np.abs(raw)) if np.isfinite(raw).any() else 0.0
        unit, how = next(((u, "magnitude") for lim, u in ((1e17, "ns"), (1e14, "us"), (1e11, "ms")) if mag > lim),
                         ("s", "default"))
    return raw * TIME_SCALE[unit], f"{unit} ({how})"


def read_csv(path: Path, opts: Mapping) -> ImuLog:
    import pandas as pd

    source = str(path)
    with path.open("rb") as f:
        if b"\0" in f.read(65536):
            raise InputError(f"{source}: NUL bytes in its first 64 KB: a binary file, not a CSV (set imu.format)")
    sep = separator(path)
    try:
        df = pd.read_csv(path, sep=sep, decimal="," if sep == ";" else ".", skipinitialspace=True,
                         na_values=["None", "none", "nan", "NaN", ""], keep_default_na=True, low_memory=False)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise InputError(f"{source}: not a readable CSV ({exc})") from exc
    df.columns = [str(c).strip() for c in df.columns]
    mapping = dict(opts.get("columns") or {}) or detect_columns(list(df.columns))
    missing = [c for c in mapping.values() if c not in df.columns]
    if missing:
        raise InputError(f"{source}: imu.columns names {missing}, not in the CSV header")
    units_cfg = opts.get("units") or {}
    t, t_unit = _parse_time(df[mapping["time"]], units_cfg.get("time", "auto"), _header_unit(mapping["time"]), source)
    a_unit, a_how = _unit("accel", units_cfg.get("accel", "auto"), _header_unit(mapping["ax"]), ACCEL_SCALE,
                          "m/s^2", source)
    w_unit, w_how = _unit("gyro", units_cfg.get("gyro", "auto"), _header_unit(mapping["wx"]), GYRO_SCALE,
                          "rad/s", source)
    acc = df[[mapping[k] for k in ("ax", "ay", "az")]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    gyr = df[[mapping[k] for k in ("wx", "wy", "wz")]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    ok = np.isfinite(t) & np.isfinite(acc).all(1) & np.isfinite(gyr).all(1)
    dropped = int((~ok).sum())
    if dropped:
        log.warning("%s: %d of %d rows without a complete IMU sample skipped", source, dropped, len(df))
    acc, gyr, t = acc[ok] * ACCEL_SCALE[a_unit], gyr[ok] * GYRO_SCALE[w_unit], t[ok]
    if a_how == "default" and len(acc):
        _check_si_accel(acc, source)
    ref = _reference_for_csv(path, opts.get("reference", "auto"))
    return ImuLog(t, acc, gyr, source, "csv",
                  {"accel": f"{a_unit} ({a_how})", "gyro": f"{w_unit} ({w_how})", "time": t_unit},
                  dropped, ref)


def _check_si_accel(acc: np.ndarray, source: str) -> None:
    """A header without units is read as m/s²; a log in g (‖a‖ ≈ 1) must not pass as m/s²."""
    med = float(np.median(np.linalg.norm(acc, axis=1)))
    if med < 3.0:
        raise InputError(f"{source}: median ‖a‖ = {med:.3g} if read as m/s² — the log looks like it is in g; "
                         "set imu.units.accel=g (or m/s^2 to insist)")


def _reference_for_csv(path: Path, setting: str | None) -> SpeedReference | None:
    """``auto``: a BorealTC-style ``pro_<id>.csv`` beside ``imu_<id>.csv``; a path: that CSV; none."""
    if setting in (None, "none"):
        return None
    if setting == "auto":
        if not path.name.startswith("imu_"):
            return None
        ref_path = path.with_name("pro_" + path.name.removeprefix("imu_"))
        if not ref_path.exists():
            return None
    else:
        ref_path = Path(setting)
    return read_reference_csv(ref_path)


def read_reference_csv(path: Path) -> SpeedReference:
    """Time plus ``speed``/``v`` (m/s), or left/right wheel speeds (``velL``/``velR``): |mean|."""
    if not path.exists():
        raise InputError(f"imu.reference: {path} does not exist")
    import pandas as pd

    df = pd.read_csv(path, skipinitialspace=True)
    cols = {_normalise(c): c for c in df.columns}
    tcol = next((cols[n] for n in _TIME_NAMES if n in cols), None)
    if tcol is None:
        raise InputError(f"{path}: reference CSV has no time column among {list(df.columns)}")
    if "speed" in cols or "v" in cols:
        speed = df[cols.get("speed", cols.get("v"))].to_numpy(float)
    elif "vell" in cols and "velr" in cols:
        speed = (df[cols["vell"]].to_numpy(float) + df[cols["velr"]].to_numpy(float)) / 2.0
    else:
        raise InputError(f"{path}: reference CSV needs 'speed' or 'velL'/'velR' columns, has {list(df.columns)}")
    ok = np.isfinite(speed) & np.isfinite(df[tcol].to_numpy(float))
    return SpeedReference(df[tcol].to_numpy(float)[ok], np.abs(speed[ok]), f"{path.name} (wheel odometry)")


# ----------------------------------------------------------------------------------------- ROS bag
def read_rosbag(path: Path, opts: Mapping) -> ImuLog:
    """ROS 1 ``.bag``, ROS 2 bag folders (sqlite3/MCAP) and ``.mcap`` through ``rosbags``."""
    from rosbags.highlevel import AnyReader

    source = str(path)
    reader = AnyReader([path])
    try:
        reader.open()
    except Exception as exc:
        raise InputError(f"{source}: not a readable ROS bag ({type(exc).__name__}: {exc})") from exc
    try:
        imu_conn = _pick_connection(reader.connections, "sensor_msgs/msg/Imu", opts.get("topic"), source, "imu.topic")
        t, acc, gyr = [], [], []
        for conn, stamp, raw in reader.messages(connections=imu_conn):
            msg = reader.deserialize(raw, conn.msgtype)
            hs = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            t.append(hs if hs > 0 else stamp * 1e-9)  # header stamp; receive time when the driver left it 0
            acc.append((msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z))
            gyr.append((msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z))
        ref = None
        if opts.get("reference", "auto") != "none":
            odom = [c for c in reader.connections if c.msgtype == "nav_msgs/msg/Odometry"]
            if odom or opts.get("odom_topic"):
                odom = _pick_connection(reader.connections, "nav_msgs/msg/Odometry", opts.get("odom_topic"),
                                        source, "imu.odom_topic")
                rt, rv = [], []
                for conn, _, raw in reader.messages(connections=odom):
                    msg = reader.deserialize(raw, conn.msgtype)
                    lin = msg.twist.twist.linear
                    rt.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
                    rv.append(float(np.sqrt(lin.x**2 + lin.y**2 + lin.z**2)))
                ref = SpeedReference(np.array(rt), np.array(rv), f"{odom[0].topic} (odometry)")
    finally:
        reader.close()
    acc_a, gyr_a = np.array(acc, float).reshape(-1, 3), np.array(gyr, float).reshape(-1, 3)
    ok = np.isfinite(acc_a).all(1) & np.isfinite(gyr_a).all(1)
    return ImuLog(np.array(t)[ok], acc_a[ok], gyr_a[ok], source, "rosbag",
                  {"accel": "m/s^2 (sensor_msgs/Imu)", "gyro": "rad/s (sensor_msgs/Imu)", "time": "s (header)"},
                  int((~ok).sum()), ref)


def _pick_connection(connections, msgtype: str, topic: str | None, source: str, key: str) -> list:
    typed = [c for c in connections if c.msgtype == msgtype]
    if topic:
        chosen = [c for c in typed if c.topic == topic]
        if not chosen:
            raise InputError(f"{source}: {key}={topic!r} is not a {msgtype} topic; "
                             f"{msgtype} topics: {sorted({c.topic for c in typed}) or 'none'}")
        return chosen
    topics = sorted({c.topic for c in typed})
    if len(topics) != 1:
        all_topics = sorted({f"{c.topic} [{c.msgtype}]" for c in connections})
        what = "no" if not topics else f"several ({', '.join(topics)})"
        raise InputError(f"{source}: {what} {msgtype} topic(s); set {key}. Topics: {', '.join(all_topics)}")
    return typed


# -------------------------------------------------------------------------------------- Ouster pcap
_PCAP_MAGIC = {b"\xd4\xc3\xb2\xa1": ("<", 1e-6), b"\xa1\xb2\xc3\xd4": (">", 1e-6),
               b"\x4d\x3c\xb2\xa1": ("<", 1e-9), b"\xa1\xb2\x3c\x4d": (">", 1e-9)}
OUSTER_IMU_PACKET = struct.Struct("<QQQ3f3f")  # sys/accel/gyro time (ns), accel (g), gyro (deg/s)


def udp_payloads(path: Path, port: int) -> tuple[list[bytes], int]:
    """UDP payloads to ``port`` in a classic pcap (Ethernet, Linux SLL or raw IPv4 link types), and the
    bytes of a last record cut off by a truncated capture (0 for a whole file).

    A documented minimal parser: IPv4 only, fragments skipped (Ouster IMU packets are 48 bytes).
    """
    data = path.read_bytes()
    if len(data) < 24 or data[:4] not in _PCAP_MAGIC:
        kind = "pcapng (convert with `editcap -F pcap`)" if data[:4] == b"\x0a\x0d\x0d\x0a" else "not a pcap"
        raise InputError(f"{path}: {kind}")
    endian, _ = _PCAP_MAGIC[data[:4]]
    linktype = struct.unpack(endian + "I", data[20:24])[0]
    l2 = {1: 14, 113: 16, 101: 0, 228: 0}
    if linktype not in l2:
        raise InputError(f"{path}: pcap link type {linktype} is not supported (Ethernet, SLL, raw IPv4)")
    out, off, rec = [], 24, struct.Struct(endian + "IIII")
    while off + 16 <= len(data):
        _, _, incl, _ = rec.unpack_from(data, off)
        if off + 16 + incl > len(data):
            break  # the capture ends inside this record
        pkt = data[off + 16: off + 16 + incl]
        off += 16 + incl
        ip = pkt[l2[linktype]:]
        if linktype == 1 and pkt[12:14] == b"\x81\x00":  # 802.1Q VLAN tag
            ip = pkt[18:]
        elif linktype == 1 and pkt[12:14] != b"\x08\x00":
            continue
        if len(ip) < 28 or ip[0] >> 4 != 4 or ip[9] != 17:
            continue
        if struct.unpack("!H", ip[6:8])[0] & 0x3FFF:  # more-fragments flag or offset: a fragment
            continue
        udp = ip[(ip[0] & 0xF) * 4:]
        if struct.unpack("!H", udp[2:4])[0] == port:
            out.append(bytes(udp[8:]))
    return out, len(data) - off


def read_ouster_pcap(path: Path, opts: Mapping) -> ImuLog:
    """IMU packets of an Ouster sensor: accel in g and gyro in deg/s by the packet format."""
    meta_path = Path(opts["metadata"]) if opts.get("metadata") else _sibling_metadata(path)
    port = 7503
    if meta_path is not None:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"imu.metadata: {meta_path} is not readable sensor metadata JSON ({exc})") from exc
        port = int(meta.get("udp_port_imu") or meta.get("config_params", {}).get("udp_port_imu", port))
    payloads, truncated = udp_payloads(path, port)
    payloads = [p for p in payloads if len(p) >= OUSTER_IMU_PACKET.size]
    if not payloads:
        raise InputError(f"{path}: no Ouster IMU packets on UDP port {port}")
    if truncated:
        log.warning("%s is truncated: its last %d bytes are part of a record, ignored", path, truncated)
    rows = np.array([OUSTER_IMU_PACKET.unpack_from(p) for p in payloads], dtype=float)
    return ImuLog(rows[:, 1] * 1e-9, rows[:, 3:6] * G0, np.radians(rows[:, 6:9]), str(path), "ouster_pcap",
                  {"accel": "g (Ouster IMU packet)", "gyro": "deg/s (Ouster IMU packet)",
                   "time": "ns (accelerometer read time)"}, truncated_bytes=truncated)


def _sibling_metadata(path: Path) -> Path | None:
    same = path.with_suffix(".json")
    if same.exists():
        return same
    jsons = sorted(p for p in path.parent.glob("*.json") if path.stem.startswith(p.stem))
    return jsons[0] if jsons else None


# ------------------------------------------------------------------------------------ simulator log
def write_sim_log(path: Path, t: np.ndarray, accel: np.ndarray, gyro: np.ndarray,
                  speed: np.ndarray | None = None) -> Path:
    """The simulator's IMU log: ``.npz`` with t (s), accel (N×3 m/s², specific force, body frame),
    gyro (N×3 rad/s) and optionally the true speed (m/s) as the reference."""
    arrays = {"t": np.asarray(t, float), "accel": np.asarray(accel, float), "gyro": np.asarray(gyro, float)}
    if speed is not None:
        arrays["speed"] = np.asarray(speed, float)
    np.savez_compressed(path, **arrays)
    return Path(path)


def read_sim(path: Path, opts: Mapping) -> ImuLog:
    try:
        with np.load(path, allow_pickle=False) as npz:
            z = {k: npz[k] for k in npz.files}  # read every member now: a truncated file fails here
    except Exception as exc:
        raise InputError(f"{path}: not a readable simulator IMU log (.npz) "
                         f"({type(exc).__name__}: {first_line(exc, 120)})") from None
    missing = [k for k in ("t", "accel", "gyro") if k not in z]
    if missing:
        raise InputError(f"{path}: simulator IMU log lacks {missing} (has {sorted(z)})")
    t, acc, gyr = z["t"], z["accel"], z["gyro"]
    if acc.ndim != 2 or gyr.ndim != 2 or acc.shape[1:] != (3,) or gyr.shape[1:] != (3,):
        raise InputError(f"{path}: accel {acc.shape} / gyro {gyr.shape} must be N×3")
    if not len(t) == len(acc) == len(gyr):
        raise InputError(f"{path}: t, accel, gyro lengths differ ({len(t)}, {len(acc)}, {len(gyr)})")
    ok = np.isfinite(t) & np.isfinite(acc).all(1) & np.isfinite(gyr).all(1)
    ref = None
    if "speed" in z and opts.get("reference", "auto") != "none":
        ref = SpeedReference(t[ok], np.abs(z["speed"][ok]), "simulator (true speed)")
    return ImuLog(t[ok], acc[ok], gyr[ok], str(path), "sim", {"accel": "m/s^2 (sim)", "gyro": "rad/s (sim)",
                  "time": "s (sim)"}, int((~ok).sum()), ref)
