"""Pre-arm checks (companion.prearm) and ``companion run --check-config``: every unsafe
configuration the issue found accepted is now refused, naming the key and the reason."""
from __future__ import annotations

import json
import math
import os
import pty
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from companion import prearm
from companion.cli import main
from companion.trajectories import load_trajectory, make_trajectory
from offboard import VehicleParams

VEHICLE = VehicleParams()


def by_name(checks) -> dict:
    return {c.name: c for c in checks}


def test_library_trajectories_are_feasible_and_bad_missions_refused(tmp_path):
    checks = by_name(prearm.check_mission("circle", 2, load_trajectory, VEHICLE))
    assert all(c.ok for c in checks.values()) and "peak collective thrust" in checks["trajectory.thrust"].detail
    (tmp_path / "nan.csv").write_text("t,p_x,p_y,p_z\n0,0,0,1\n0.1,nan,0,1\n0.2,0,0,1\n")
    (tmp_path / "header.csv").write_text("t,p_x,p_y,p_z\n")
    for name, mode, needle in [("nonexistent", 1, "unknown trajectory"), ("circle", 3, "mode 3"),
                               (str(tmp_path / "nan.csv"), 1, "not finite"),
                               (str(tmp_path / "header.csv"), 1, "at least two"),
                               (str(tmp_path / "missing.csv"), 1, "no such")]:
        (check,) = prearm.check_mission(name, mode, load_trajectory, VEHICLE)
        assert not check.ok and check.kind == "error" and needle in check.detail, check


def test_thrust_beyond_the_vehicle_is_refused_rates_beyond_it_warned():
    circle = make_trajectory("circle", 2)  # 37 m/s² collective: 31.6 N on 0.85 kg
    heavy = by_name(prearm.check_trajectory(circle, VehicleParams(mass=1.5)))
    assert not heavy["trajectory.thrust"].ok and heavy["trajectory.thrust"].kind == "error"
    assert prearm.failures(heavy.values()) == [heavy["trajectory.thrust"]]
    slow = by_name(prearm.check_trajectory(circle, VehicleParams(body_rate_max=(0.5, 0.5, 0.5))))
    assert slow["trajectory.thrust"].ok and not slow["trajectory.rates"].ok
    assert slow["trajectory.rates"].kind == "warning" and not prearm.failures(slow.values())


def _write(path: Path, data: bytes, mode: int) -> str:
    path.write_bytes(data)
    os.chmod(path, mode)
    return str(path)


def test_signing_key_presence_mode_and_length(tmp_path):
    good = _write(tmp_path / "good.key", os.urandom(32).hex().encode(), 0o600)
    assert prearm.check_signing_key(good)[0].ok
    for path, needle in [(str(tmp_path / "missing.key"), "cannot be opened"),
                         (_write(tmp_path / "open.key", os.urandom(32).hex().encode(), 0o644), "chmod 600"),
                         (_write(tmp_path / "short.key", os.urandom(10), 0o600), "32 raw bytes")]:
        (check,) = prearm.check_signing_key(path)
        assert not check.ok and check.kind == "error" and needle in check.detail


def test_tls_and_credential_files(tmp_path):
    cert = _write(tmp_path / "node.pem", b"cert", 0o644)
    session = SimpleNamespace(tls_root_ca="", tls_certificate=cert, tls_private_key=str(tmp_path / "missing.key"),
                              auth_password_file=_write(tmp_path / "pw", b"secret\n", 0o644), auth_dictionary_file="")
    checks = by_name(prearm.check_session_files(session))
    assert checks["telemetry.session.tls_certificate"].ok
    assert not checks["telemetry.session.tls_private_key"].ok
    assert "chmod 600" in checks["telemetry.session.auth_password_file"].detail
    os.chmod(session.auth_password_file, 0o600)
    assert prearm.check_session_files(session)[-1].ok


def test_folders_and_devices(tmp_path):
    assert prearm.check_writable_dir("service.state_dir", tmp_path / "new" / "state").ok
    assert not prearm.check_writable_dir("service.state_dir", "/etc/passwd/state").ok
    master, slave = pty.openpty()
    try:
        assert prearm.check_device("links.gnss.port.url", os.ttyname(slave)).ok
        fc = prearm.check_device("links.fc.connection", f"serial://{tmp_path}/fc:921600")
        assert not fc.ok and fc.kind == "device" and f"{tmp_path}/fc not present" in fc.detail
        assert prearm.check_device("links.fc.connection", "udpin://0.0.0.0:14540").ok
    finally:
        os.close(master)
        os.close(slave)


def test_runtime_heading_dip_and_position_checks():
    assert prearm.check_heading_vs_fc(math.radians(359.0), math.radians(2.0)).ok
    off = prearm.check_heading_vs_fc(math.radians(40.0), math.radians(10.0))
    assert not off.ok and "30.0 deg" in off.detail
    at_rest = np.array([0.0, 0.0, 9.81])  # specific force, FLU
    field = np.array([0.2, 0.0, -0.4])  # northern hemisphere: pointing down
    assert prearm.check_mag_dip(field, at_rest, 47.4).ok
    flipped = prearm.check_mag_dip(field * np.array([1.0, 1.0, -1.0]), at_rest, 47.4)
    assert not flipped.ok and "magnetometer axes" in flipped.detail
    assert not prearm.check_mag_dip(field, at_rest, -33.9).ok
    here = (47.3977, 8.5456, 488.0)
    assert prearm.check_gnss_vs_fc(here, (47.39773, 8.5456, 490.0)).ok  # 3 m north
    far = prearm.check_gnss_vs_fc(here, (47.3982, 8.5456, 488.0))
    assert not far.ok and "m from the RTK fix" in far.detail
    rates = by_name(prearm.check_stream_rates({"HIGHRES_IMU": 395.0, "GGA": 2.0}, {"HIGHRES_IMU": 400, "GGA": 5}))
    assert rates["runtime.rate.HIGHRES_IMU"].ok and not rates["runtime.rate.GGA"].ok


@pytest.fixture
def site(tmp_path):
    """A site file as the README's deployment has the operator write it, with devices that
    are there (ptys) and folders of this test."""
    fds = [pty.openpty() for _ in range(2)]
    gnss, mag = (os.ttyname(s) for _, s in fds)
    path = tmp_path / "companion.toml"
    path.write_text(f"""
[service]
state_dir = "{tmp_path / 'state'}"
[mission]
trajectory = "hover"
[links.fc]
connection = "udpin://127.0.0.1:24541"
[links.gnss.port]
url = "{gnss}"
[links.mag.port]
url = "{mag}"
[recording]
path = "{tmp_path / 'recordings'}"
""")
    yield path
    for m, s in fds:
        os.close(m)
        os.close(s)


def test_check_config_passes_a_good_site_and_names_what_fails(site, tmp_path, capsys):
    assert main(["run", "--config", str(site), "--check-config"]) == 0
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1].startswith("ready: 0 failed")
    key = _write(tmp_path / "fc.key", os.urandom(32).hex().encode(), 0o644)
    argv = ["run", "--config", str(site), "--set", f"links.fc.signing_key_file={json.dumps(key)}",
            "--set", "mission.trajectory=nonexistent", "--check-config", "--json"]
    assert main(argv) == 1
    report = json.loads(capsys.readouterr().out)
    failed = {c["name"] for c in report["checks"] if not c["ok"]}
    assert not report["ready"] and failed == {"mission.trajectory", "links.fc.signing_key_file"}
    assert report["configuration"]["mission"]["trajectory"] == "nonexistent"


def test_run_refuses_to_start_on_a_failed_check(site, tmp_path, caplog):
    assert main(["run", "--config", str(site), "--set", "mission.mode=3", "--set", "mission.trajectory=circle"]) == 2
    assert any("pre-arm mission.trajectory" in r.getMessage() and "mode 3" in r.getMessage() for r in caplog.records)
    assert any("refusing to start" in r.getMessage() for r in caplog.records)
