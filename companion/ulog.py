"""PX4 ULog in: sensors for the estimator, the FC's EKF2 and setpoints beside it (pyulog).

Topics: IMU ``sensor_combined`` or ``vehicle_imu`` and GNSS ``vehicle_gps_position`` or
``sensor_gps`` (of each pair the one logged with more samples; ``vehicle_imu`` holds
integrated deltas, divided by their dt), magnetometer ``vehicle_magnetometer`` (calibrated;
else the raw ``sensor_mag``, which ``calibrate-mag`` always takes), FC attitude and EKF2
``vehicle_attitude``, ``vehicle_local_position``; for ``inspect --ulog`` also
``vehicle_rates_setpoint`` and ``vehicle_angular_velocity``. PX4 (NED world, FRD body) is
converted by :mod:`links.frames`. Times: the log's own clock (FC boot, µs → s). A log
without a field this reads (another PX4 version's layout) is a ValueError naming it.

GNSS: σ from the receiver's own ``eph`` (horizontal, per axis) / ``epv`` and speed accuracy
``s_variance_m_s`` (a 1-σ in m/s despite its name), ``fix_type`` mapped to
:class:`~estimator.FixQuality`. PX4 stamps a fix when its message is parsed; the receiver
measured it ``EKF2_GPS_DELAY`` earlier (the log's parameter, as EKF2 itself assumes), so a
fix is valid at ``timestamp − EKF2_GPS_DELAY`` and reached the FC at ``timestamp``.
Heights: AMSL (``alt``, ``altitude_msl_m``) — EKF2's origin ``ref_alt`` is AMSL too.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator import FixQuality, LocalFrame
from links.frames import frd_to_flu, ned_to_enu, q_ned_frd_to_enu_flu

from .sensorlog import Reference, SensorLog, Stream, local_frame_and_fixes

TOPICS = ("sensor_combined", "vehicle_imu", "vehicle_gps_position", "sensor_gps", "vehicle_magnetometer", "sensor_mag",
          "vehicle_attitude", "vehicle_local_position", "vehicle_rates_setpoint", "vehicle_angular_velocity")

PX4_FIX_QUALITY = {2: FixQuality.SINGLE, 3: FixQuality.SINGLE, 4: FixQuality.DGPS, 5: FixQuality.RTK_FLOAT,
                   6: FixQuality.RTK_FIXED, 8: FixQuality.DEAD_RECKONING}
"""PX4 ``fix_type`` (0-1 none, 2 2-D, 3 3-D, 4 RTCM code differential, 5 RTK float, 6 RTK
fixed, 8 extrapolated) → NMEA quality; anything else is invalid."""


def open_ulog(path: str | Path):
    """The parsed log (only the topics used here). ValueError for a file pyulog cannot read."""
    from pyulog import ULog  # only the log commands need it

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no ULog file {path}")
    try:
        return ULog(str(path), message_name_filter_list=list(TOPICS))
    except Exception as e:  # pyulog raises bare Exceptions on bad headers
        raise ValueError(f"{path}: not a readable ULog ({e})") from e


def _fields_named(read):
    """A topic without a field ``read(path, ...)`` expects: a ValueError naming the field."""

    @functools.wraps(read)
    def wrapped(path, *args, **kwargs):
        try:
            return read(path, *args, **kwargs)
        except KeyError as e:
            raise ValueError(f"{path}: a logged topic lacks the field {e} (a PX4 layout this reader does not know)") from e

    return wrapped


def _topic(ulog, name: str, instance: int = 0) -> dict | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == instance and len(d.data["timestamp"]):
            return d.data
    return None


def _largest(ulog, *names: str) -> tuple[str | None, dict | None]:
    found = [(n, d) for n in names if (d := _topic(ulog, n)) is not None]
    return max(found, key=lambda nd: len(nd[1]["timestamp"])) if found else (None, None)


def _vec(d: dict, fmt: str, n: int = 3) -> np.ndarray:
    return np.column_stack([np.asarray(d[fmt.format(i)], dtype=float) for i in range(n)])


def _seconds(d: dict, key: str = "timestamp") -> np.ndarray:
    return np.asarray(d[key if key in d else "timestamp"], dtype=float) * 1e-6


def _imu(ulog) -> tuple[str, Stream]:
    name, d = _largest(ulog, "sensor_combined", "vehicle_imu")
    if d is None:
        raise ValueError("the log has no IMU topic (sensor_combined or vehicle_imu)")
    if name == "sensor_combined":
        t, gyro, accel = _seconds(d), _vec(d, "gyro_rad[{}]"), _vec(d, "accelerometer_m_s2[{}]")
    else:
        t = _seconds(d, "timestamp_sample")
        dta = np.asarray(d["delta_angle_dt"], dtype=float)[:, None] * 1e-6
        dtv = np.asarray(d["delta_velocity_dt"], dtype=float)[:, None] * 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            gyro, accel = _vec(d, "delta_angle[{}]") / dta, _vec(d, "delta_velocity[{}]") / dtv
    keep = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    return name, Stream(t[keep], np.hstack([frd_to_flu(gyro[keep]), frd_to_flu(accel[keep])]))


def _lla_deg(d: dict) -> np.ndarray:
    if "latitude_deg" in d:  # PX4 ≥ 1.14
        return np.column_stack([d["latitude_deg"], d["longitude_deg"], d["altitude_msl_m"]]).astype(float)
    return np.column_stack([np.asarray(d["lat"], float) * 1e-7, np.asarray(d["lon"], float) * 1e-7,
                            np.asarray(d["alt"], float) * 1e-3])


def gnss_receiver_latency_s(ulog) -> float:
    """How long before PX4 stamps a fix the receiver measured it: ``EKF2_GPS_DELAY`` (ms)."""
    return float(ulog.initial_parameters.get("EKF2_GPS_DELAY", 0.0)) * 1e-3


def declination_rad(ulog) -> float | None:
    """The declination EKF2 stored (``EKF2_MAG_DECL``, deg), None when EKF2 looks it up from
    its world magnetic model and never saved one (0 with ``EKF2_DECL_TYPE`` bit 0 set)."""
    p = ulog.initial_parameters
    if "EKF2_MAG_DECL" not in p:
        return None
    value = float(p["EKF2_MAG_DECL"])
    if value == 0.0 and int(p.get("EKF2_DECL_TYPE", 0)) & 1:
        return None
    return math.radians(value)


def _gnss(ulog):
    name, d = _largest(ulog, "vehicle_gps_position", "sensor_gps")
    if d is None:
        return None, None, (), np.zeros(0)
    arrival = _seconds(d)
    t = _seconds(d, "timestamp_sample") - gnss_receiver_latency_s(ulog)
    eph, epv = np.asarray(d["eph"], float), np.asarray(d["epv"], float)
    quality = np.array([PX4_FIX_QUALITY.get(int(f), FixQuality.INVALID) for f in d["fix_type"]])
    vel = np.column_stack([d["vel_e_m_s"], d["vel_n_m_s"]]).astype(float)
    vel[np.asarray(d["vel_ned_valid"]) == 0] = np.nan
    frame, fixes, rows = local_frame_and_fixes(t, _lla_deg(d), np.column_stack([eph, eph, epv]), quality, vel,
                                               np.asarray(d["s_variance_m_s"], float),
                                               np.asarray(d["satellites_used"]))
    return name, frame, fixes, arrival[rows]


def _mag(ulog, raw: bool, instance: int) -> tuple[str | None, Stream | None]:
    names = ("sensor_mag",) if raw else ("vehicle_magnetometer", "sensor_mag")
    for name in names:
        d = _topic(ulog, name, instance)
        if d is not None:
            field = _vec(d, "magnetometer_ga[{}]") if name == "vehicle_magnetometer" else np.column_stack(
                [d["x"], d["y"], d["z"]]).astype(float)
            keep = np.all(np.isfinite(field), axis=1)
            return name, Stream(_seconds(d, "timestamp_sample")[keep], frd_to_flu(field[keep]))
    return None, None


@_fields_named
def mag_fields(path: str | Path, instance: int = 0) -> np.ndarray:
    """Raw (uncalibrated: ``sensor_mag``) magnetometer samples (N, 3), body FLU, Gauss, for
    ``calibrate-mag``."""
    _, mag = _mag(open_ulog(path), raw=True, instance=instance)
    if mag is None:
        raise ValueError(f"{path}: no sensor_mag instance {instance} in this log")
    return mag.v


def _attitude(ulog) -> Stream | None:
    d = _topic(ulog, "vehicle_attitude")
    if d is None:
        return None
    q = _vec(d, "q[{}]", 4)
    keep = np.all(np.isfinite(q), axis=1) & (np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-3)
    return Stream(_seconds(d, "timestamp_sample")[keep], q_ned_frd_to_enu_flu(q[keep]))


def ekf2_reference(ulog, frame=None) -> Reference | None:
    """EKF2's ``vehicle_local_position`` and ``vehicle_attitude``; in ``frame`` when EKF2
    had a geodetic origin (``xy_global``, finite ``ref_lat``/``ref_lon``) — ``ref_alt`` is
    AMSL like the fixes' heights here — else in EKF2's own local frame."""
    d = _topic(ulog, "vehicle_local_position")
    att = _attitude(ulog)
    if d is None or att is None:
        return None
    t = _seconds(d, "timestamp_sample")
    p = ned_to_enu(np.column_stack([d["x"], d["y"], d["z"]]).astype(float))
    v = ned_to_enu(np.column_stack([d["vx"], d["vy"], d["vz"]]).astype(float))
    ref = np.column_stack([d["ref_lat"], d["ref_lon"], d["ref_alt"]]).astype(float)
    has_ref = (np.asarray(d["xy_global"]) != 0) & np.all(np.isfinite(ref), axis=1)
    in_frame = frame is not None and bool(has_ref.any())
    if in_frame:
        # EKF2's origin can move (a reset); each sample is placed through its own origin.
        k = np.maximum.accumulate(np.where(has_ref, np.arange(len(t)), 0))
        lla = np.column_stack([np.radians(ref[k, 0]), np.radians(ref[k, 1]), ref[k, 2]])
        p = p + frame.to_enu(lla)
    keep = np.all(np.isfinite(p), axis=1)
    return Reference("EKF2", Stream(t[keep], p[keep]), Stream(t[keep], v[keep]), att,
                     np.asarray(d["xy_valid"])[keep] != 0, in_frame)


@_fields_named
def read_ulog(path: str | Path, mag_instance: int = 0) -> SensorLog:
    """A ULog as a :class:`~companion.sensorlog.SensorLog` with EKF2 as its reference."""
    ulog = open_ulog(path)
    imu_topic, imu = _imu(ulog)
    gnss_topic, frame, fixes, arrival = _gnss(ulog)
    mag_topic, mag = _mag(ulog, raw=False, instance=mag_instance)
    decl = declination_rad(ulog)
    info = {"ulog_imu_topic": imu_topic, "ulog_gnss_topic": gnss_topic, "ulog_mag_topic": mag_topic,
            "gnss_receiver_latency_s": gnss_receiver_latency_s(ulog),
            "declination_source": "the log (EKF2_MAG_DECL)" if decl is not None else "config"}
    return SensorLog(source=str(path), imu=imu, fixes=fixes, fix_arrival=arrival, mag=mag,
                     attitude=_attitude(ulog), frame=frame, reference=ekf2_reference(ulog, frame),
                     declination_rad=decl, info=info)


@dataclass(frozen=True)
class FcLog:
    """What ``companion inspect --ulog`` lays beside a recording, on the FC clock (s):
    EKF2 (positions in EKF2's own local ENU frame), the rate setpoints PX4 tracked and the
    rates it measured (body FLU, rad/s), the collective thrust setpoint (0-1, up), the raw
    gyro (``sensor_combined``, FLU rad/s: the samples PX4 also sends as HIGHRES_IMU)."""

    ekf2: Reference
    rates_setpoint: Stream | None
    thrust_setpoint: Stream | None
    angular_velocity: Stream | None
    gyro: Stream | None = None


@_fields_named
def read_fc_log(path: str | Path) -> FcLog:
    ulog = open_ulog(path)
    ekf2 = ekf2_reference(ulog)
    if ekf2 is None:
        raise ValueError(f"{path}: no vehicle_local_position / vehicle_attitude in this log")
    sp = _topic(ulog, "vehicle_rates_setpoint")
    rates = thrust = None
    if sp is not None:
        t = _seconds(sp)
        rates = Stream(t, frd_to_flu(np.column_stack([sp["roll"], sp["pitch"], sp["yaw"]]).astype(float)))
        thrust = Stream(t, -np.asarray(sp["thrust_body[2]"], dtype=float)[:, None])
    av = _topic(ulog, "vehicle_angular_velocity")
    omega = None if av is None else Stream(_seconds(av, "timestamp_sample"), frd_to_flu(_vec(av, "xyz[{}]")))
    sc = _topic(ulog, "sensor_combined")
    gyro = None if sc is None else Stream(_seconds(sc), frd_to_flu(_vec(sc, "gyro_rad[{}]")))
    return FcLog(ekf2, rates, thrust, omega, gyro)


def utc_offset_s(path: str | Path) -> float:
    """UTC − log time (s) of the log's fixes at their validity: the median over the fixes
    with a UTC time (``time_utc_usec``), their validity as in :func:`read_ulog`."""
    ulog = open_ulog(path)
    _, d = _largest(ulog, "vehicle_gps_position", "sensor_gps")
    utc = np.asarray(d["time_utc_usec"], dtype=float) * 1e-6 if d is not None else np.zeros(0)
    if not np.any(utc > 0):
        raise ValueError(f"{path}: no GNSS UTC time in this log, an NMEA capture cannot be placed on its clock")
    t = _seconds(d, "timestamp_sample") - gnss_receiver_latency_s(ulog)
    return float(np.median(utc[utc > 0] - t[utc > 0]))


def with_nmea(log: SensorLog, ulog_path: str | Path, nmea_path: str | Path) -> SensorLog:
    """``log`` with its fixes replaced by an NMEA capture's (``links.GnssDecoder``), each at
    its UTC time of validity mapped onto the log's clock through the log's own GNSS UTC
    (:func:`utc_offset_s`), arriving when valid (``--delay`` adds latency). The capture's
    heights are ellipsoidal, EKF2's origin AMSL: EKF2's origin is then fitted (least squares)."""
    from links import GnssDecoder

    offset = utc_offset_s(ulog_path)
    fixes = [f for f in GnssDecoder().decode(0.0, Path(nmea_path).read_bytes())
             if f.utc_time is not None and f.lla is not None]
    if not fixes:
        raise ValueError(f"{nmea_path}: no NMEA fix with a UTC date and time (RMC + GGA)")
    frame = LocalFrame(*map(float, fixes[0].lla))
    moved = tuple(dataclasses.replace(f, t=f.utc_time - offset, position=frame.to_enu(f.lla)) for f in fixes)
    t0, t1 = log.imu.t[0], log.imu.t[-1]
    moved = tuple(f for f in moved if f.t <= t1)  # earlier ones count as before alignment, like the log's own
    if not any(f.t >= t0 for f in moved):
        raise ValueError(f"{nmea_path}: no fix inside the log's time span (UTC {t0 + offset:.0f}-{t1 + offset:.0f} s)")
    ref = log.reference
    if ref is not None:
        ref = dataclasses.replace(ref, in_frame=False)
    return dataclasses.replace(log, fixes=moved, fix_arrival=np.array([f.t for f in moved]), frame=frame,
                               reference=ref, info={**log.info, "gnss_source": str(nmea_path),
                                                    "ulog_gnss_topic": None, "gnss_receiver_latency_s": 0.0})
