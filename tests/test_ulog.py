"""PX4 ULog in: the real F450 log (robologs, PX4 v1.12, FMUv5) read, converted to ENU/FLU,
run through the estimator beside the log's own EKF2 (``companion estimate --ulog``)."""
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
pytestmark = pytest.mark.skipif(not ULOG.is_file(), reason="../shared/data/real is absent")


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


def test_public_case_completes_without_divergence():
    r = _estimate()
    assert r["aligned"] and r["divergences"] == 0
    assert r["fixes"] == 19 and r["fixes_fused"] + r["fixes_rejected"] + r["fixes_before_alignment"] == 19
    assert math.isfinite(r["ekf2_horizontal_rms_diff_m"]) and r["ekf2_position_samples"] > 50
    # EKF2 never fused this GPS horizontally (xy_valid 0): its origin is unknown, aligned.
    assert r["ekf2_xy_valid_fraction"] == 0.0 and r["ekf2_origin"].startswith("aligned")
    # Roll/pitch are observable from the same IMU by both filters.
    assert r["ekf2_roll_rms_diff_deg"] < 2.0 and r["ekf2_pitch_rms_diff_deg"] < 2.0
    assert r["imu_rate_hz"] == pytest.approx(200.0, rel=0.05)


def test_declination_moves_yaw_by_its_value():
    """EKF2 took its declination from its world magnetic model (about −6° here); ours is
    configured. The yaw difference moves by exactly what we set, in the right direction."""
    d0 = _estimate("--mag-declination", "0")["ekf2_yaw_mean_diff_deg"]
    d6 = _estimate("--mag-declination", "-6")["ekf2_yaw_mean_diff_deg"]
    assert d6 - d0 == pytest.approx(6.0, abs=0.5)
    assert abs(d6) < 2.0 < abs(d0)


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


def test_bad_inputs_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(b"not a ulog at all" * 10)
    rc, _, err = _cli("estimate", "--ulog", str(junk))
    assert rc == 2 and "not a readable ULog" in err
    rc, _, err = _cli("estimate", "--ulog", str(tmp_path / "missing.ulg"))
    assert rc == 2 and "no ULog file" in err
    # The log's raw magnetometer has 10 samples: too few to calibrate, said so.
    rc, _, err = _cli("calibrate-mag", "--ulog", str(ULOG))
    assert rc == 2 and "10 magnetometer samples" in err
    rc, _, err = _cli("calibrate-mag", "--ulog", str(ULOG), "--simulate")
    assert rc == 2 and "give --simulate" in err


def test_plots_written(tmp_path):
    r = _estimate("--plot", str(tmp_path))
    assert {Path(p).name for p in r["plots"]} == {"log_position.png", "log_attitude.png", "log_fix_residuals.png"}
    assert all(Path(p).stat().st_size > 10_000 for p in r["plots"])
