"""PX4 ULog in: the real F450 log (robologs, PX4 v1.12, FMUv5) read, converted to ENU/FLU,
run through the estimator beside the log's own EKF2 (``companion estimate --ulog``); and
``companion inspect --ulog``'s time alignment of a ULog with a recording, on a synthetic
pair with a known clock offset (no real matching ULog + recording exists)."""
from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from estimator import FixQuality
from estimator import quaternion as quat

pytest.importorskip("pyulog")

ULOG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "ulog" / "robologs_px4_fmuv5_f450_test.ulg"
needs_log = pytest.mark.skipif(not ULOG.is_file(), reason="../shared/data/real is absent")


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def _estimate(*extra: str) -> dict:
    rc, out, err = _cli("estimate", "--ulog", str(ULOG), "--json", *extra)
    assert rc == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def log():
    if not ULOG.is_file():
        pytest.skip("../shared/data/real is absent")
    from companion.ulog import read_ulog

    return read_ulog(ULOG)


def test_topics_counts_and_gnss_decode(log):
    # INDEX.md: sensor_combined 1737, vehicle_gps_position 19 (fix 3, eph 5.5 → 2.2 m),
    # vehicle_magnetometer 19, vehicle_attitude 113.
    assert len(log.imu) == 1737 and len(log.fixes) == 19 and len(log.mag) == 19 and len(log.attitude) == 113
    assert log.info["ulog_imu_topic"] == "sensor_combined" and log.info["ulog_gnss_topic"] == "vehicle_gps_position"
    first, last = log.fixes[0], log.fixes[-1]
    assert first.fix_quality == FixQuality.SINGLE and first.satellites == 14
    np.testing.assert_allclose(first.position, 0.0, atol=1e-6)  # origin = first valid fix
    np.testing.assert_allclose(np.degrees(first.lla[:2]), [31.7534189, 119.9146501], atol=1e-9)
    assert first.sigma.tolist() == pytest.approx([5.458, 5.458, 9.356], abs=1e-3)  # eph, eph, epv
    assert last.sigma[0] == pytest.approx(2.221, abs=1e-3)
    # Valid EKF2_GPS_DELAY (110 ms) before PX4 stamped it.
    assert first.t == pytest.approx(3.237874 - 0.110) and log.fix_arrival[0] == pytest.approx(3.237874)
    # GPS converging: 9 m of climb reported while the hop went up and down about 1 m.
    assert last.position[2] - first.position[2] == pytest.approx(1.909 + 7.166, abs=0.01)


def test_frames_gravity_and_attitude_agree(log):
    """Accelerometer at rest reads +g up in FLU, and the FC attitude (NED/FRD converted)
    rotates it onto world up: frames and quaternion convention match end to end."""
    rest = (log.imu.t > 3.3) & (log.imu.t < 3.8)
    f = log.imu.v[rest, 3:].mean(axis=0)
    assert f[2] == pytest.approx(9.76, abs=0.05)
    # The FC attitude starts later; in the second rest (landed 6.67-8.2 s) they overlap.
    t_att = log.attitude.t
    quiet = (t_att > 6.9) & (t_att < 8.0)
    for t, q in zip(t_att[quiet], log.attitude.v[quiet]):
        k = np.searchsorted(log.imu.t, t)
        up = quat.rotate(q, log.imu.v[k - 5:k + 5, 3:].mean(axis=0))
        assert math.degrees(math.acos(up[2] / np.linalg.norm(up))) < 5.0


@needs_log
def test_vehicle_imu_deltas_become_rates():
    """Without sensor_combined the integrated vehicle_imu deltas are divided by their dt:
    the same specific force at rest (FLU, +g up) as sensor_combined."""
    from pyulog import ULog

    from companion.ulog import _imu

    name, imu = _imu(ULog(str(ULOG), message_name_filter_list=["vehicle_imu"]))
    assert name == "vehicle_imu" and len(imu) == 19
    rest = imu.t < 4.5
    assert imu.v[rest, 5].mean() == pytest.approx(9.76, abs=0.1)
    assert np.all(np.abs(imu.v[rest, :3]) < 0.05)


@needs_log
def test_public_case_completes_without_divergence():
    r = _estimate()
    assert r["aligned"] and r["divergences"] == 0
    assert r["fixes"] == 19 and r["fixes_fused"] + r["fixes_rejected"] + r["fixes_before_alignment"] == 19
    assert math.isfinite(r["ekf2_horizontal_rms_diff_m"]) and r["ekf2_position_samples"] > 50
    # EKF2 never fused this GPS horizontally (xy_valid 0): its origin is unknown, fitted.
    assert r["ekf2_xy_valid_fraction"] == 0.0 and r["ekf2_origin"] == "least-squares offset"
    # Roll/pitch are observable from the same IMU by both filters.
    assert r["ekf2_roll_rms_diff_deg"] < 2.0 and r["ekf2_pitch_rms_diff_deg"] < 2.0
    assert r["imu_rate_hz"] == pytest.approx(200.0, rel=0.05)


@needs_log
def test_declination_moves_yaw_by_its_value():
    """EKF2 took its declination from its world magnetic model (about −6° here); ours is
    configured. The yaw difference moves by exactly what we set, in the right direction."""
    d0 = _estimate("--mag-declination", "0")["ekf2_yaw_mean_diff_deg"]
    d6 = _estimate("--mag-declination", "-6")["ekf2_yaw_mean_diff_deg"]
    assert d6 - d0 == pytest.approx(6.0, abs=0.5)
    assert abs(d6) < 2.0 < abs(d0)


@needs_log
def test_added_delay_is_compensated():
    r = _estimate("--delay", "0.3")
    assert r["gnss_latency_s"] == pytest.approx(0.41) and r["divergences"] == 0 and r["fixes_fused"] >= 10


def test_nmea_capture_placed_by_utc(log, tmp_path):
    """An NMEA capture of the same fixes (made here from the log's own GPS: no real pair
    exists) lands on the log's clock at the fixes' validity, through the log's GNSS UTC."""
    from pyulog import ULog

    from companion.ulog import with_nmea
    from links import encode_gnss_epoch

    d = ULog(str(ULOG), message_name_filter_list=["vehicle_gps_position"]).get_dataset("vehicle_gps_position").data
    lines = b"".join(
        encode_gnss_epoch(utc * 1e-6, np.array([math.radians(lat * 1e-7), math.radians(lon * 1e-7), alt * 1e-3]), 1, 14,
                          np.array([eph, eph, epv]), None)
        for utc, lat, lon, alt, eph, epv in zip(d["time_utc_usec"], d["lat"], d["lon"], d["alt"], d["eph"], d["epv"]))
    path = tmp_path / "gps.nmea"
    path.write_bytes(lines)
    moved = with_nmea(log, ULOG, path)
    assert len(moved.fixes) == len(log.fixes)
    # UTC sits on the receiver's 0.2 s epochs; PX4's parse-time stamps jitter around them
    # (up to 27 ms in this log), so the NMEA times are the more exact ones.
    np.testing.assert_allclose([f.t for f in moved.fixes], [f.t for f in log.fixes], atol=0.04)
    np.testing.assert_allclose(np.array([f.position for f in moved.fixes])[:, :2],
                               np.array([f.position for f in log.fixes])[:, :2], atol=0.02)
    rc, out, err = _cli("estimate", "--ulog", str(ULOG), "--nmea", str(path), "--json")
    assert rc == 0, err
    assert json.loads(out)["divergences"] == 0


@needs_log
def test_bad_inputs_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(b"not a ulog at all" * 10)
    rc, _, err = _cli("estimate", "--ulog", str(junk))
    assert rc == 2 and "not a readable ULog" in err
    rc, _, err = _cli("estimate", "--ulog", str(tmp_path / "missing.ulg"))
    assert rc == 2 and "--ulog" in err and "no such file" in err
    # The log's raw magnetometer has 10 samples: too few to calibrate, said so.
    rc, _, err = _cli("calibrate-mag", "--ulog", str(ULOG))
    assert rc == 2 and "10 magnetometer samples" in err
    rc, _, err = _cli("calibrate-mag", "--ulog", str(ULOG), "--simulate")
    assert rc == 2 and "give --simulate" in err


@needs_log
def test_plots_written(tmp_path):
    r = _estimate("--plot", str(tmp_path))
    assert {Path(p).name for p in r["plots"]} == {"log_position.png", "log_attitude.png", "log_fix_residuals.png"}
    assert all(Path(p).stat().st_size > 10_000 for p in r["plots"])


# --- inspect --ulog: the alignment on a synthetic pair -------------------------------------

OFFSET_S = 1000.25  # process clock − FC clock
LATENCY_S = 0.002  # smallest FC → companion transport delay
ORIGIN_SHIFT = np.array([3.0, -2.0, 1.0])  # EKF2's local origin vs the companion's


def _truth(t_fc: np.ndarray):
    """A climbing circle at 1 m/s, heading along the velocity, rolling and pitching."""
    t = np.asarray(t_fc, dtype=float)
    p = np.stack([2 * np.cos(0.5 * t), 2 * np.sin(0.5 * t), 1 + 0.1 * t], axis=-1)
    v = np.stack([-np.sin(0.5 * t), np.cos(0.5 * t), np.full_like(t, 0.1)], axis=-1)
    q = quat.from_euler(np.stack([0.2 * np.sin(2 * t), 0.1 * np.cos(3 * t), 0.5 * t + np.pi / 2], axis=-1))
    rates = np.stack([0.3 * np.sin(2 * t), 0.2 * np.cos(3 * t), np.full_like(t, 0.5)], axis=-1)
    return p, v, q, rates


def _synthetic_recording(path: Path, reboot: bool = False) -> None:
    """FC bytes (HEARTBEAT, HIGHRES_IMU at 100 Hz from FC time 1 s to 6 s) arriving
    OFFSET_S + LATENCY_S + jitter later; estimates at 50 Hz and setpoints at 100 Hz of
    _truth on the process clock. ``reboot``: 2 s of an earlier FC boot (FC time 100-102 s)
    recorded before."""
    from pymavlink.dialects.v20 import common as mavlink

    from companion.recording import Recorder
    from companion.service import load_service_settings
    from estimator import NavState
    from links import Chunk
    from offboard import PilotCommand

    _, table = load_service_settings()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(4)
    t_fc = np.arange(1.0, 6.0, 0.01)
    with Recorder(path, {"config": table}) as rec:
        hb = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(mav)
        rec.chunk(Chunk("fc", 1.0 + OFFSET_S, hb))
        for k in range(200 if reboot else 0):
            old = mav.highres_imu_encode(int(100e6) + 10_000 * k, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0,
                                         0, 0, 0, 0, 0, 0, 0, 0)
            rec.chunk(Chunk("fc", OFFSET_S - 2.5 + 0.01 * k, old.pack(mav)))
        for k, t in enumerate(t_fc):
            arrival = t + OFFSET_S + LATENCY_S + rng.exponential(0.003)
            p, v, q, rates = _truth(t)
            imu = mav.highres_imu_encode(int(round(t * 1e6)), 0.0, 0.0, -9.81, rates[0], -rates[1], -rates[2],
                                         0, 0, 0, 0, 0, 0, 0, 0)  # FRD
            rec.chunk(Chunk("fc", arrival, imu.pack(mav)))
            if k % 2 == 0:
                rec.estimate(t + OFFSET_S, NavState(t=t + OFFSET_S, p=p, v=v, q=q, covariance=np.eye(15) * 1e-4))
            rec.setpoint(PilotCommand(t + OFFSET_S, rates, 0.5, np.zeros(3), 8.0, "mpc", 1.0))


def _fc_log(shift_s: float = 0.0, gyro_shift_s: float = 0.0):
    """EKF2, PX4's rate setpoints and its gyro at 250 Hz as a ULog holds them, on the FC
    clock (+ ``shift_s``: a wrong alignment; + ``gyro_shift_s``: a log on another clock),
    positions in EKF2's own origin."""
    from companion.sensorlog import Reference, Stream
    from companion.ulog import FcLog

    t_pos, t_att = np.arange(0.5, 6.5, 0.1), np.arange(0.5, 6.5, 0.02)
    p, v, _, _ = _truth(t_pos)
    _, _, q, _ = _truth(t_att)
    t_sp = np.arange(1.003, 6.0, 0.01)  # PX4 logs a setpoint when it arrived
    rates = _truth(t_sp - 0.003)[3]
    ekf2 = Reference("EKF2", Stream(t_pos + shift_s, p - ORIGIN_SHIFT), Stream(t_pos + shift_s, v),
                     Stream(t_att + shift_s, q), np.ones(len(t_pos), bool), in_frame=False)
    t_imu = np.arange(0.5, 6.5, 0.004)
    return FcLog(ekf2, Stream(t_sp + shift_s, rates), None, Stream(t_sp + shift_s, _truth(t_sp)[3]),
                 Stream(t_imu + shift_s + gyro_shift_s, _truth(t_imu)[3]))


@pytest.fixture(scope="module")
def synthetic_pair(tmp_path_factory):
    from companion.fcalign import read_companion_side

    path = tmp_path_factory.mktemp("pair") / "flight.mcap"
    _synthetic_recording(path)
    return path, read_companion_side(path)


def test_alignment_recovers_the_clock_offset(synthetic_pair):
    from companion.fcalign import align, format_alignment

    _, side = synthetic_pair
    s, series = align(side, _fc_log())
    # The lower envelope of arrival − FC time: the offset plus the smallest delay seen.
    assert s["ulog_clock_offset_s"] == pytest.approx(OFFSET_S + LATENCY_S, abs=0.002)
    assert s["ulog_clock_samples"] == 500 and s["ulog_clock_stretches"] == 1
    assert s["ulog_overlap_s"] == pytest.approx(5.0, abs=0.05)
    # Same motion on one time base: the differences are the map's few ms at 1 m/s.
    assert s["ekf2_horizontal_rms_diff_m"] < 0.01 and s["ekf2_vertical_rms_diff_m"] < 0.01
    assert s["ekf2_attitude_rms_diff_deg"] < 0.5
    assert s["ekf2_origin_offset_m"] == pytest.approx(ORIGIN_SHIFT.tolist(), abs=0.01)
    assert s["setpoint_rates_rms_diff_radps"] < 0.01 and s["px4_rate_tracking_rms_radps"] < 0.01
    # HIGHRES_IMU time_usec and the ULog's timestamps: one clock, the gyro matches at lag 0.
    assert s["ulog_gyro_lag_ms"] == 0.0 and s["ulog_gyro_rms_diff_radps"] < 1e-3
    assert "FC clock → recording clock" in format_alignment({"ulog": "a", "recording": "b", **s})


def test_misaligned_log_shows_up(synthetic_pair):
    """The comparison is only as good as the time base: the same log 0.3 s off differs by
    the motion in 0.3 s that no origin fit absorbs (0.2 m on this circle)."""
    from companion.fcalign import align

    _, side = synthetic_pair
    s, _ = align(side, _fc_log(shift_s=0.3))
    assert s["ekf2_horizontal_rms_diff_m"] > 0.1 and s["setpoint_rates_rms_diff_radps"] > 0.05
    # A log whose stamps are 20 ms off the messages' is found out by the gyro match.
    s, _ = align(side, _fc_log(gyro_shift_s=0.02))
    assert s["ulog_gyro_lag_ms"] == pytest.approx(20.0, abs=1.0)


def test_alignment_through_an_fc_reboot(tmp_path):
    """A recording that spans an FC reboot holds two stretches of FC clock; the ULog (one
    boot) is mapped through the one that covers it."""
    from companion.fcalign import align, read_companion_side

    path = tmp_path / "reboot.mcap"
    _synthetic_recording(path, reboot=True)
    s, _ = align(read_companion_side(path), _fc_log())
    assert s["ulog_clock_stretches"] == 2 and s["ulog_clock_stretch"] == 1
    assert s["ulog_clock_offset_s"] == pytest.approx(OFFSET_S + LATENCY_S, abs=0.002)
    assert s["ekf2_horizontal_rms_diff_m"] < 0.01 and s["ulog_gyro_lag_ms"] == 0.0


@needs_log
def test_inspect_cli_end_to_end(synthetic_pair):
    """The real ULog beside the synthetic recording (no real pair exists): the command maps
    the log's FC times (3.27-12.2 s) through the recording's clock (FC 1-6 s) and compares
    where they overlap; a pair that does not overlap is a clear error."""
    from companion.fcalign import align

    path, side = synthetic_pair
    rc, out, err = _cli("inspect", str(path), "--ulog", str(ULOG), "--json")
    assert rc == 0, err
    s = json.loads(out)
    assert s["format"] == "mcap+ulog" and s["ulog_clock_offset_s"] == pytest.approx(OFFSET_S + LATENCY_S, abs=0.002)
    assert s["ulog_overlap_s"] == pytest.approx(6.0 - 3.27, abs=0.05)
    with pytest.raises(ValueError, match="do not overlap"):
        align(side, _fc_log(shift_s=100.0))


PX4_SITL = Path(__file__).resolve().parents[1] / ".." / "shared" / "px4-sitl"
PX4_INSTANCE = 7  # ports 14547 (companion) / 14557 (GCS); instance 0 may be another test's


def _px4_pair(tmp: Path, seconds: float = 8.0) -> tuple[Path, Path]:
    """A real PX4 SITL (SIH) run, on the ground: its companion link recorded with the
    project's Recorder (arrival-stamped raw MAVLink, as the service records it) until
    ``seconds`` after "Ready for takeoff"; returns (recording, the ULog PX4 wrote: its
    logger runs from boot in SITL)."""
    import os
    import signal
    import socket
    import subprocess
    import time

    from companion.recording import Recorder
    from companion.service import load_service_settings
    from links import Chunk

    # PX4 calls its modules through px4-<name> links next to the binary; the shared copy
    # holds them as plain files, so a private bin folder of real links is made here.
    bin_dir = tmp / "bin"
    bin_dir.mkdir()
    for f in (PX4_SITL / "bin").iterdir():
        if f.name == "px4-alias.sh":
            (bin_dir / f.name).write_bytes(f.read_bytes())
        elif f.name.startswith("px4"):
            (bin_dir / f.name).symlink_to(PX4_SITL / "bin" / "px4")
    work = tmp / "px4"
    work.mkdir()
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}", PX4_SIM_MODEL="sihsim_quadx",
               PX4_SIMULATOR="sihsim")
    log_out = work / "px4.out"
    px4 = subprocess.Popen([str(bin_dir / "px4"), "-i", str(PX4_INSTANCE), "-d", str(PX4_SITL / "etc"), "-w", str(work)],
                           stdout=log_out.open("w"), stderr=subprocess.STDOUT, start_new_session=True, env=env)
    recording = tmp / "px4.mcap"
    ready = False
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as comp:
            comp.bind(("127.0.0.1", 14540 + PX4_INSTANCE))
            comp.settimeout(0.05)
            _, table = load_service_settings()
            deadline = time.monotonic() + 40.0
            with Recorder(recording, {"config": table}) as rec:
                while time.monotonic() < deadline:
                    try:
                        data, _ = comp.recvfrom(65536)
                        rec.chunk(Chunk("fc", time.monotonic(), data))
                    except socket.timeout:
                        pass
                    if not ready and "Ready for takeoff" in log_out.read_text(errors="ignore"):
                        ready, deadline = True, time.monotonic() + seconds
    finally:
        px4.send_signal(signal.SIGINT)
        try:
            px4.wait(5.0)
        except subprocess.TimeoutExpired:
            px4.kill()
            px4.wait()
    if not ready:
        pytest.skip(f"PX4 SITL instance {PX4_INSTANCE} did not become ready: {log_out.read_text()[-300:]}")
    ulogs = sorted(work.glob("log/**/*.ulg"))
    assert ulogs, "PX4 wrote no ULog"
    return recording, ulogs[-1]


@pytest.fixture(scope="module")
def px4_pair(tmp_path_factory):
    if not (PX4_SITL / "bin" / "px4").is_file():
        pytest.skip("../shared/px4-sitl is absent")
    return _px4_pair(tmp_path_factory.mktemp("px4"))


def test_real_px4_sitl_log_beside_its_recorded_link(px4_pair):
    """A real pair: PX4's ULog beside the recording of the MAVLink it sent. PX4 stamps
    HIGHRES_IMU with the clock of its ULog: the received gyro matches the logged one at
    0 ms lag (its noise makes the match sharp even at rest), and the log maps onto the
    recording's clock."""
    recording, ulog = px4_pair
    rc, out, err = _cli("inspect", str(recording), "--ulog", str(ulog), "--json")
    assert rc == 0, err
    s = json.loads(out)
    assert s["ulog_gyro_lag_ms"] == 0.0 and s["ulog_gyro_samples"] > 200
    # The same samples: far closer than the signal, and 5 ms off is much worse.
    assert s["ulog_gyro_rms_diff_radps"] < 0.2 * s["ulog_gyro_rms_radps"]
    assert s["ulog_gyro_rms_diff_at_5ms_radps"] > 2.0 * s["ulog_gyro_rms_diff_radps"]
    assert s["ulog_overlap_s"] > 5.0 and s["ulog_clock_stretches"] == 1
    assert s["px4_rate_tracking_rms_radps"] is not None


def test_real_px4_sitl_log_estimated_beside_ekf2(px4_pair):
    """A current PX4 log (``latitude_deg``-style GNSS fields, EKF2 with a geodetic origin):
    compared in one frame, no origin fitted."""
    _, ulog = px4_pair
    rc, out, err = _cli("estimate", "--ulog", str(ulog), "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["ekf2_origin"] == "reference point" and r["ekf2_xy_valid_fraction"] > 0.5
    assert r["aligned"] and r["divergences"] == 0 and r["fixes_fused"] > 20
    assert r["ekf2_horizontal_rms_diff_m"] < 1.0 and r["ekf2_roll_rms_diff_deg"] < 1.0


@needs_log
def test_second_magnetometer_instance_and_unknown_layouts(log, monkeypatch):
    from companion import ulog as ulog_module

    other = ulog_module.read_ulog(ULOG, mag_instance=1)
    assert len(other.mag) == 19 and not np.allclose(other.mag.v[0], log.mag.v[0])
    # A layout without a field it reads: an error naming the field, no traceback.
    real = ulog_module._lla_deg
    monkeypatch.setattr(ulog_module, "_lla_deg", lambda d: real({k: v for k, v in d.items() if k != "lat"}))
    rc, _, err = _cli("estimate", "--ulog", str(ULOG))
    assert rc == 2 and "lacks the field 'lat'" in err
