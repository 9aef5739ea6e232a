"""The new user's probe (issue 13): every bad invocation is refused with exit code 2 and one
line naming the option or file, never a traceback; Ctrl-C and a closed pipe end quietly;
the same quantity has the same range on every command. Each case runs ``companion`` as a
subprocess, as a user would."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.report import error_table

ROOT = Path(__file__).resolve().parents[1]
REAL_NMEA = ROOT.parent / "shared" / "data" / "real" / "nmea" / "gpsd_nmea-rtk.log"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def companion(*args: str, cwd: Path, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def refused(result: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit 2, no traceback, one line on stderr naming what was wrong."""
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("probe")
    (d / "header-only.csv").write_text("t,p_x,p_y,p_z\n")
    (d / "nan-row.csv").write_text("t,p_x,p_y,p_z\n0,0,0,1\n0.1,nan,0,1\n0.2,0,0,1\n")
    (d / "existing.mcap").write_bytes(b"")
    (d / "a folder").mkdir()
    os.mkfifo(d / "fifo.log")
    return d


CASES = [
    # (argv, what the message must name)
    (["sitl", "--delay", "-1"], ["--delay", "[0, 2]"]),
    (["sitl", "--delay", "nan"], ["--delay", "finite"]),
    (["sitl", "--delay", "5"], ["--delay", "[0, 2]"]),
    (["fly", "--delay", "3"], ["--delay", "[0, 2]"]),  # the same range as sitl's
    (["estimate", "--delay", "2.5"], ["--delay", "[0, 2]"]),
    (["sweep", "--scenario", "1", "--delay", "-0.1"], ["--delay", "[0, 2]"]),
    (["sitl", "--companion-port", "70000"], ["--companion-port", "65535"]),
    (["sitl", "--timeout", "0"], ["--timeout"]),
    (["sitl", "--noise", "gnss.rate_hz=-3"], ["--noise", "rate_hz"]),  # was the child's error, in a temp log
    (["sitl", "--mode", "0"], ["--mode"]),
    (["bench", "--seconds", "0"], ["--seconds"]),
    (["trajectory", "line", "--dt", "0"], ["--dt"]),
    (["trajectory", "line", "--dt", "1e-7"], ["--dt"]),  # was a hang
    (["trajectory", "line", "--csv", "{d}/a folder"], ["--csv", "a folder", "directory"]),
    (["trajectory", "{d}/header-only.csv"], ["header-only.csv", "at least two"]),
    (["trajectory", "{d}/nan-row.csv"], ["nan-row.csv", "not finite", "line 3"]),
    (["trajectory", "{d}/missing.csv"], ["missing.csv", "no such file"]),
    (["trajectory", "circle", "--mode", "3"], ["circle", "mode 3"]),
    (["fly", "--trajectory", "{d}/nan-row.csv"], ["nan-row.csv", "not finite"]),
    (["inspect", "{d}/a folder"], ["a folder", "directory"]),
    (["inspect", "{d}/fifo.log"], ["fifo.log", "not a regular file"]),
    (["inspect", "{d}/header-only.csv"], ["header-only.csv", "not an NMEA capture"]),
    (["replay", "{d}/missing.mcap"], ["missing.mcap"]),
    (["run", "--record", "{d}/existing.mcap", "--check-config"], ["--record", "existing.mcap", "exists"]),
    (["run", "--config", "{d}/missing.toml"], ["--config", "missing.toml"]),
    (["run", "--summary", "{d}/a folder"], ["--summary", "a folder"]),
    (["run", "--set", "mission.start=sometimes"], ["mission.start", "sometimes"]),
    (["calibrate-mag", "--min-coverage", "2"], ["--min-coverage"]),
    (["ground", "--duration", "-1"], ["--duration"]),
]


@pytest.mark.parametrize("argv, needles", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_invocation_is_refused_naming_it(files, argv, needles):
    argv = [a.format(d=files) for a in argv]
    refused(companion(*argv, cwd=files), *[n.format(d=files) for n in needles])


def test_run_refuses_an_unknown_mission_trajectory(files):
    """The pre-arm checks refuse it (log lines: the failed check, then the refusal)."""
    result = companion("run", "--set", "mission.trajectory=nonexistent", cwd=files)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    line = next(x for x in result.stderr.splitlines() if "pre-arm mission.trajectory" in x)
    assert "nonexistent" in line and "unknown trajectory" in line
    assert "refusing to start" in result.stderr


def test_input_with_spaces_in_its_name_is_read(files, tmp_path):
    if not REAL_NMEA.exists():
        pytest.skip(f"{REAL_NMEA} not available")
    spaced = tmp_path / "my capture (1).log"
    spaced.write_bytes(REAL_NMEA.read_bytes())
    result = companion("inspect", str(spaced), "--json", cwd=tmp_path)
    assert result.returncode == 0 and '"gga_fix_quality"' in result.stdout, result.stderr


def test_ctrl_c_during_planning_is_a_clean_interruption(tmp_path):
    """The race is planned for tens of seconds; Ctrl-C there ends with rc 130 and a line."""
    # An empty plan cache, so the race is planned, not read back.
    env = {**ENV, "AGILE_COMPANION_CACHE": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "trajectory", "race", "--mode", "3"], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        # Wait until it is planning (the progress line), then interrupt it.
        line = proc.stderr.readline()
        assert "planning" in line and time.monotonic() < deadline, line
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30.0)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err


def test_closed_output_pipe_ends_quietly(tmp_path):
    """``companion ... | head``: the reader goes away; no BrokenPipeError traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "trajectory", "line", "--json"], cwd=tmp_path,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # before it writes: its first write meets a closed pipe
    err = proc.stderr.read().decode()
    proc.wait(60.0)
    assert proc.returncode == 141 and "Traceback" not in err, err


def test_compare_has_no_percentage_against_a_benchmark_that_rounds_to_zero():
    result = {"tracking_position_rmse_m": 0.01, "tracking_x_rmse_m": 0.02}
    benchmark = {"tracking_position_rmse_m": 3.4e-8, "tracking_x_rmse_m": 0.01}
    table = error_table(result, "tracking", "t", benchmark)
    total = next(line for line in table.splitlines() if line.startswith("Total position"))
    x = next(line for line in table.splitlines() if line.startswith("X-axis"))
    assert "%" not in total and "+" not in total and total.rstrip().endswith("—")
    assert x.rstrip().endswith("+100.0")


def test_a_second_vehicle_on_the_same_ports_is_refused(tmp_path):
    """A second ``sitl --vehicle-only`` on the ports of a running one: refused naming the
    option, the first one untouched."""
    ports = ["--companion-local-port", "24581", "--gcs-local-port", "28572", "--companion-port", "24590",
             "--gcs-port", "24591"]
    first = subprocess.Popen([sys.executable, "-m", "companion.cli", "sitl", "--vehicle-only", *ports,
                              "--status-out", str(tmp_path / "status.json"), "--duration", "60"],
                             cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90.0
        while not (tmp_path / "status.json").exists():
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        refused(companion("sitl", "--vehicle-only", *ports, "--duration", "1", cwd=tmp_path),
                "24581", "--companion-local-port")
        assert first.poll() is None
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(30.0)


@pytest.mark.parametrize("outcome, faults, rc", [
    ({"completed": True, "crashed": False}, [], 0),
    ({"completed": False, "crashed": True}, [], 1),  # was 0
    ({"completed": False, "crashed": False}, [], 1),
    ({"completed": False, "crashed": False}, ["gps_loss@1"], 0),  # the fault's failsafe is the result
    ({"completed": False, "crashed": True}, ["gps_loss@1"], 1),
])
def test_fly_exit_code_says_whether_the_flight_succeeded(monkeypatch, capsys, outcome, faults, rc):
    from companion import cli, experiments

    monkeypatch.setattr(experiments, "run_fly", lambda args: (dict(outcome), None))
    argv = ["fly", "--trajectory", "hover", "--json"] + [x for f in faults for x in ("--fault", f)]
    assert cli.main(argv) == rc


def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sitl_stops_its_children_and_cleans_up_on_a_signal(tmp_path, sig):
    """What timeout(1) and CI send: the vehicle and the service are stopped and waited for,
    the temporary run folder is removed, rc 128 + signal, one line."""
    env = {**ENV, "TMPDIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "sitl", "--trajectory", "hover", "--timeout", "300"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120.0
        while len(children := _children(proc.pid)) < 2:  # the vehicle, then the service
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        assert list(tmp_path.glob("companion-sitl-*"))
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60.0)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and "vehicle and service stopped" in err
    assert not any(Path(f"/proc/{c}").exists() for c in children)
    assert not list(tmp_path.glob("companion-sitl-*"))


@pytest.mark.parametrize("sig,rc", [(signal.SIGINT, 130), (signal.SIGTERM, 0)])
def test_run_stopped_by_a_signal_says_so(tmp_path, sig, rc):
    """`companion run` waiting for its devices (none plugged in) and stopped: Ctrl-C ends
    with 130, systemd's SIGTERM with 0, and the journal names the phase and the signal."""
    site = tmp_path / "site.toml"
    text = (ROOT / "config" / "companion.toml").read_text()
    for old, new in [('trajectory = "race"', 'trajectory = "hover"'),
                     ("/var/lib/agile-companion", str(tmp_path / "var")),
                     ('"/dev/gnss"', f'"{tmp_path / "no-gnss"}"'), ('"/dev/mag"', f'"{tmp_path / "no-mag"}"')]:
        assert old in text
        text = text.replace(old, new)
    site.write_text(text)
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "run", "--config", str(site)], cwd=tmp_path,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        seen = ""
        while "started" not in seen and time.monotonic() < deadline and proc.poll() is None:
            seen += proc.stderr.readline()
        assert proc.poll() is None and "started" in seen, seen
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30.0)
    finally:
        proc.kill()
    assert proc.returncode == rc, seen + err
    assert f"by {signal.Signals(sig).name}" in err and "Traceback" not in err, err
