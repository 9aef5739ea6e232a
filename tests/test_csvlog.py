"""The generic sensor CSV (``companion estimate --csv``, ``calibrate-mag --csv``): the
documented columns, column mappings, bad files, and the real Xsens DOT export with its
magnetometer."""
from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.csvlog import mag_fields, parse_columns, read_csv_log
from estimator import quaternion as quat

DOT = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "ekf_imu_gt"
       / "ansfl_StraightLine_RAW_XsensDOT1_20220707_111110.csv")
HEADING_DEG = 30.0
FIELD_ENU = np.array([0.0, 0.25, -0.4])  # north and down, as in the northern hemisphere


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def _write_rest_csv(path: Path, seconds: float = 4.0, rate: float = 100.0) -> None:
    """A vehicle at rest, level, heading HEADING_DEG (ENU yaw): IMU at ``rate`` with a
    little noise, RTK fixes at 5 Hz and a magnetometer at 25 Hz in the same file."""
    rng = np.random.default_rng(1)
    q = quat.from_euler([0.0, 0.0, math.radians(HEADING_DEG)])
    mag_body = quat.rotate_inverse(q, FIELD_ENU)
    rows = ["t,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z,mag_x,mag_y,mag_z,pos_e,pos_n,pos_u,sigma_h,sigma_v,"
            "fix_quality"]
    for k in range(int(seconds * rate)):
        g = rng.normal(0.0, 0.002, 3)
        a = np.array([0.0, 0.0, 9.80665]) + rng.normal(0.0, 0.02, 3)
        m = ",".join(f"{v:.6f}" for v in mag_body) if k % 4 == 0 else ",,"
        fix = "1.0,2.0,0.5,0.02,0.03,4" if k % 20 == 0 else ",,,,,"
        rows.append(f"{k / rate:.4f},{g[0]:.6f},{g[1]:.6f},{g[2]:.6f},{a[0]:.5f},{a[1]:.5f},{a[2]:.5f},{m},{fix}")
    path.write_text("\n".join(rows) + "\n")


def test_documented_columns_read_and_estimated(tmp_path):
    path = tmp_path / "rest.csv"
    _write_rest_csv(path)
    log = read_csv_log(path)
    assert len(log.imu) == 400 and len(log.mag) == 100 and len(log.fixes) == 20
    assert log.fixes[0].sigma.tolist() == [0.02, 0.02, 0.03] and int(log.fixes[0].fix_quality) == 4
    rc, out, err = _cli("estimate", "--csv", str(path), "--mag-declination", "0", "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["aligned"] and r["divergences"] == 0 and r["fixes_rejected"] == 0 and r["fixes_fused"] >= 15
    assert r["imu_rate_hz"] == pytest.approx(100.0)
    assert r["final_position_m"] == pytest.approx([1.0, 2.0, 0.5], abs=0.05)
    roll, pitch, yaw = r["final_rpy_deg"]
    assert abs(roll) < 1.0 and abs(pitch) < 1.0 and yaw == pytest.approx(HEADING_DEG, abs=2.0)
    # Without fixes it never aligns, and says why.
    imu_only = tmp_path / "imu.csv"
    imu_only.write_text("\n".join(path.read_text().splitlines()[:50]).replace(",1.0,2.0,0.5,0.02,0.03,4", ",,,,,,"))
    rc, out, err = _cli("estimate", "--csv", str(imu_only), "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert not r["aligned"] and r["not_aligned_reason"] == "no GNSS fix in the log"
    # The human table too.
    rc, out, _ = _cli("estimate", "--csv", str(path))
    assert rc == 0 and "fixes fused / rejected" in out and "divergences" in out


def test_column_mapping_with_scales(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("time_us,wx,wy,wz,ax,ay,az\n0,10,0,0,0,0,9.8\n1000,20,0,0,0,0,9.8\n")
    spec = ["t=time_us*1e-6,accel_x=ax,accel_y=ay,accel_z=az", "gyro_x=wx*0.01,gyro_y=wy,gyro_z=wz*-1"]
    log = read_csv_log(path, parse_columns(spec))
    assert log.imu.t.tolist() == [0.0, 0.001]
    assert log.imu.v[:, 0].tolist() == pytest.approx([0.1, 0.2])
    assert not log.fixes and log.mag is None
    assert parse_columns(["xsens_dot"])["gyro_x"] == ("Gyr_X", pytest.approx(math.pi / 180.0))


@pytest.mark.parametrize("content, columns, message", [
    ("a,b\n1,2\n", [], "no time column"),
    ("t,x\n0,1\n", [], "needs gyro_x/y/z and accel_x/y/z"),
    ("t,gyro_x\n0,1\n", [], "give all of gyro_x, gyro_y, gyro_z"),
    ("t,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n1,0,0,0,0,0,9.8\n0.5,0,0,0,0,0,9.8\n", [],
     "time goes back at line 3"),
    ("time\n0\n", ["t=time,gyro_x=Gx"], "mapped columns not in the header: gyro_x=Gx"),
    ("t\n0\n", ["speed=v"], "unknown column name 'speed'"),
    ("t\n0\n", ["gyro_x"], "is not NAME=HEADER"),
    ("t\n0\n", ["t=t*fast"], "not a number"),
    ("", [], "empty file"),
])
def test_bad_files_are_clear_errors(tmp_path, content, columns, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    args = ["estimate", "--csv", str(path)] + [a for c in columns for a in ("--columns", c)]
    rc, _, err = _cli(*args)
    assert rc == 2 and message in err


@pytest.mark.skipif(not DOT.is_file(), reason="../shared/data/real is absent")
def test_xsens_dot_magnetometer_through_the_mapping():
    fields = mag_fields(DOT, parse_columns(["xsens_dot"]))
    # INDEX.md: 6796 rows at 120 Hz, |m| = 1.244 ± 0.011 (normalised units).
    assert fields.shape == (6796, 3)
    norms = np.linalg.norm(fields, axis=1)
    assert norms.mean() == pytest.approx(1.244, abs=0.002) and norms.std() == pytest.approx(0.011, abs=0.003)
    log = read_csv_log(DOT, parse_columns(["xsens_dot"]))
    assert np.median(np.diff(log.imu.t)) == pytest.approx(1 / 120, rel=0.01)
    # A straight line turns through too few attitudes: the fit refuses it (degenerate data,
    # or too little of the sphere covered), naming why.
    rc, _, err = _cli("calibrate-mag", "--csv", str(DOT), "--columns", "xsens_dot")
    assert rc == 2 and ("cover" in err or "degenerate" in err), err
