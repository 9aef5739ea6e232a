"""The service against the real PX4 flight stack: PX4 SITL + SIH from ``../shared/px4-sitl``
(skipped without it), NMEA and magnetometer lines made from SIH's truth, on the loopback
interface, each flight bounded in time. What is asserted is behaviour (the flight completes,
PX4's own mode after a failsafe), never latency.

The flights below fail today for a reason outside the loopback: PX4's rate loop lags the
commanded body rates (~90 ms roll/pitch, ~190 ms yaw) and the MPC, which assumes they are
flown at once, chatters and diverges within the first second of take-off (issue 11 item 3).
They are xfail (not strict) until the MPC models that lag; the infrastructure tests pass.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.experiments import library_config, load_settings
from companion.loopback import LoopbackRun
from companion.px4_loopback import Px4Loopback, fly_px4_loopback
from sitl import DeviceFault, Px4Bridge, Px4BridgeConfig, Px4Sitl

PX4_DIR = Path(__file__).resolve().parents[2] / "shared" / "px4-sitl"

needs_px4 = pytest.mark.skipif(not (PX4_DIR / "bin" / "px4").is_file(), reason=f"no PX4 SITL in {PX4_DIR}")

# One lap of the race track (its first 7 gates) at what the SIH airframe can fly: 20 N on
# 1 kg leaves ~10 m/s² of horizontal acceleration; 31 s.
RACE_LAP = {"v_max": 5.0, "a_max": 4.0, "thrust_max": 17.5}


def _flight(tmp_path, name: str, **kwargs) -> dict:
    return fly_px4_loopback(name, 1, LoopbackRun(tmp_path), px4_dir=PX4_DIR, **kwargs)


def _landed_disarmed(run_directory: Path) -> bool:
    """PX4 disarmed on the ground at the end, as its HEARTBEAT and SIH's truth say."""
    truth = np.load(run_directory / "truth.npz")
    return not truth["armed"][-1] and truth["p"][-1, 2] < 0.1


def test_missing_px4_is_a_clear_error(tmp_path, capsys):
    assert main(["sitl", "--autopilot", "px4", "--px4", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "nowhere" / "bin" / "px4") in err[0]


@needs_px4
def test_bridge_streams_truth_and_devices(tmp_path):
    """PX4 boots in a temp dir, the bridge gets SIH truth at the requested rate (also after
    PX4's reboot for a parameter) and puts the spawn point where it was told, and NMEA and
    $PCMAG lines come out of the ptys."""
    import serial

    # With a parameter: PX4 boots twice, and the truth rate must be asked for again.
    px4 = Px4Sitl(PX4_DIR, tmp_path / "px4", params={"COM_OF_LOSS_T": 1.5})
    sim = load_settings().sim
    bridge = Px4Bridge(sim.gnss, sim.mag, Px4BridgeConfig(
        gnss_pty=str(tmp_path / "gnss"), mag_pty=str(tmp_path / "mag"), display_port=px4.ports.display_remote,
        px4_port=px4.ports.display_local, spawn_xy=(5.0, -2.0), truth_out=str(tmp_path / "truth.npz")))
    bridge.start()
    try:
        px4.start()
        px4.wait_ready(60.0)
        bridge.wait_origin(10.0)
        with serial.Serial(str(tmp_path / "gnss"), timeout=0.1) as gnss, \
                serial.Serial(str(tmp_path / "mag"), timeout=0.1) as mag:
            deadline = time.monotonic() + 3.0
            got = b""
            while time.monotonic() < deadline and (b"GGA" not in got or b"$PCMAG" not in got):
                got += gnss.read(4096) + mag.read(4096)
        assert b"GGA" in got and b"$PCMAG" in got
        time.sleep(4.0)  # the bridge re-asks for its rate in any second that fell short
    finally:
        assert px4.stop() is not None
        summary = bridge.stop()
    assert px4.proc.poll() is not None
    truth = np.load(tmp_path / "truth.npz")
    last = truth["t"] > truth["t"][-1] - 2.0
    # PX4 sends 25 Hz unless asked; asked for 100 Hz (99 Hz measured quiet; a busy machine
    # slows PX4's lockstep clock), the last 2 s must be well above PX4's own rate.
    assert last.sum() / 2.0 >= 40.0
    p, q = truth["p"][-1], truth["q"][-1]
    np.testing.assert_allclose(p, [5.0, -2.0, 0.0], atol=0.05)
    yaw = np.degrees(np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)))
    assert abs(yaw - 90.0) < 5.0  # SIH spawns facing north
    assert not truth["armed"].any()
    assert any(e["event"] == "mode" for e in summary["events"])


@needs_px4
def test_px4_parameters_hold_after_the_reboot(tmp_path):
    """IMU_INTEG_RATE acts only from the next boot: set, saved, and in force after it."""
    px4 = Px4Sitl(PX4_DIR, tmp_path / "px4", params={"IMU_INTEG_RATE": 400, "COM_OF_LOSS_T": 2.5})
    try:
        px4.start()
        px4.wait_ready(60.0)
        shown = px4.shell("param", "show", "IMU_INTEG_RATE") + px4.shell("param", "show", "COM_OF_LOSS_T")
    finally:
        px4.stop()
    assert px4.log.read_text().count("px4 starting") == 2
    assert "IMU_INTEG_RATE" in shown and ": 400" in shown and ": 2.5000" in shown


@needs_px4
@pytest.mark.slow
def test_hover_completes(tmp_path):
    result = _flight(tmp_path, "hover", timeout=120.0)
    assert result["completed"], (result["phase"], result["failsafe_reason"], result["px4_modes"])
    assert not result["crashed"]
    assert result["tracking_position3d_rmse_m"] < 0.1
    assert _landed_disarmed(tmp_path)


@needs_px4
@pytest.mark.slow
def test_line_completes(tmp_path):
    result = _flight(tmp_path, "line", timeout=120.0)
    assert result["completed"], (result["phase"], result["failsafe_reason"], result["px4_modes"])
    assert not result["crashed"]
    assert result["tracking_position3d_rmse_m"] < 0.2
    assert _landed_disarmed(tmp_path)


@needs_px4
@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="measured: the 5 m/s lap on PX4 SIH completed 2 of 6 runs; the others track "
                                        "within ~5 cm for 12 s, fall behind in the climbing turn (reference z 2.1 -> "
                                        "6.2 m), the MPC's dynamics gap passes max_gap and it fails safe; not yet fixed")
def test_race_lap_slowed_completes(tmp_path):
    gates = library_config().race.gates[:7]
    result = _flight(tmp_path, "race", overrides={**RACE_LAP, "gates": gates}, timeout=150.0)
    assert result["completed"], (result["phase"], result["failsafe_reason"], result["px4_modes"])
    assert not result["crashed"]
    assert _landed_disarmed(tmp_path)


@needs_px4
@pytest.mark.slow
def test_signing_on_refuses_an_fc_that_does_not_sign(tmp_path):
    """With a key the service signs what it sends and accepts only signed frames. This PX4
    build has no MAVLink signing (no SETUP_SIGNING, nothing it sends is signed), so the
    service must never take it for a connected FC: no arming, the frames counted unsigned."""
    loop = Px4Loopback("hover", 1, LoopbackRun(tmp_path), px4_dir=PX4_DIR, signing=True)
    try:
        loop.start_vehicle()
        loop.start_service()
        time.sleep(15.0)
    finally:
        loop.stop()
    events = loop.vehicle_summary()["events"]
    assert not any(e["event"] == "arm" for e in events)
    status = json.loads(loop.run.summary.read_text())
    fc = status["links"]["fc"]
    assert fc["counters"]["unsigned"] > 100
    assert fc["heartbeat_age_s"] is None and not fc["messages"]  # no PX4 frame was taken
    assert status["phase"] == "waiting"


def _modes(events: list[dict]) -> list[tuple[float, str]]:
    """PX4's mode changes (t, "MAIN.SUB") as the bridge saw its HEARTBEAT."""
    return [(e["t"], f"{e['main']}.{e['sub']}" if e["sub"] else e["main"]) for e in events if e["event"] == "mode"]


@needs_px4
@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="measured: 'GNSS stale' -> PX4 AUTO.LOITER in 3 of 4 full runs; once the "
                                        "estimator's NIS divergence check fired first ('estimator diverged' -> land)")
def test_gnss_outage_hands_px4_a_hold(tmp_path):
    """The RTK receiver unplugged 4 s after arming for longer than the GNSS timeout: the
    service fails safe to the FC's position hold, and PX4 says it is in AUTO.LOITER."""
    result = _flight(tmp_path, "hover", timeout=90.0,
                     faults=[DeviceFault(device="gnss", at_s=4.0, duration_s=6.0, after_arm=True)])
    events = json.loads((tmp_path / "truth.json").read_text())["events"]
    unplugged = next(e["t"] for e in events if e["event"] == "unplug")
    assert "GNSS" in (result["failsafe_reason"] or "")
    assert "AUTO.LOITER" in [m for t, m in _modes(events) if t > unplugged]


@needs_px4
@pytest.mark.slow
def test_offboard_loss_is_px4s_failsafe(tmp_path):
    """The service killed as it starts the take-off (offboard setpoints stop): PX4's own
    offboard-loss failsafe (COM_OF_LOSS_T 1 s) takes the vehicle out of OFFBOARD into one
    of its failsafe modes (with no RC and COM_OBL_RC_ACT 0 this build picks AUTO.RTL)."""
    loop = Px4Loopback("hover", 1, LoopbackRun(tmp_path), px4_dir=PX4_DIR)
    log = tmp_path / "service.log"
    try:
        loop.start_vehicle()
        loop.start_service()
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and loop.service.poll() is None and "takeoff" not in log.read_text():
            time.sleep(0.02)
        assert loop.service.poll() is None, "the service ended before the take-off"
        loop.service.kill()
        killed = time.monotonic()
        time.sleep(12.0)  # COM_OF_LOSS_T 1 s, then PX4's failsafe (2 s measured quiet; later on a busy machine)
    finally:
        loop.stop()
    events = loop.vehicle_summary()["events"]
    modes = _modes(events)
    names = [m for _, m in modes]
    assert "OFFBOARD" in names
    # PX4's next mode after OFFBOARD (its 1 Hz HEARTBEAT may report OFFBOARD after the kill).
    t_failsafe, failsafe = modes[names.index("OFFBOARD") + 1]
    assert failsafe in ("AUTO.RTL", "AUTO.LAND", "AUTO.LOITER")
    # COM_OF_LOSS_T (1 s) plus up to a HEARTBEAT period, and the time the service needed to die.
    assert killed < t_failsafe < killed + 1.0 + 2.5
    assert not any(e["event"] == "crash" for e in events)
