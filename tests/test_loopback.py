"""End to end in real time: the virtual vehicle and the service as separate processes on
their real links (MAVLink/UDP, NMEA and magnetometer on ptys, Zenoh), one hover flight.

One flight feeds several checks (each is a behaviour a user relies on): it completes and
tracks, a ground station in this process sees the state at the configured rate and the
vehicle leave, the GNSS cable pulled mid-flight is survived without a restart, the
recording replays to exactly the recorded estimates, setpoints and decisions, and inspect reads the recording.
"""
import threading
import time

import pytest

from companion.ground import GroundConfig, GroundView
from companion.inspect import inspect_path
from companion.loopback import LoopbackRun, fly_loopback, free_tcp_port
from companion.replay import replay_service
from links import SessionConfig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    run = LoopbackRun(tmp_path_factory.mktemp("loopback"))
    port = free_tcp_port()
    ground = GroundView(GroundConfig(pattern="agile/*", session=SessionConfig(
        listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)))
    ground.start()
    seen: dict = {"rates": [], "alive_after": None}
    done = threading.Event()

    def watch():
        while not done.is_set():
            for row in ground.rows():
                if row["alive"] and row["rate_hz"]:
                    seen["rates"].append(row["rate_hz"])
            time.sleep(0.25)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    # The GNSS receiver is unplugged 3 s after arming (mid-climb/hover) for 0.6 s: the
    # serial link must reconnect on its own. The GNSS timeout is raised above the outage
    # so the flight goes on (what an outage longer than the timeout does is the
    # failsafe's business, tested in test_flight).
    result = fly_loopback(
        "hover", 1, run, timeout=150.0,
        service_overrides={"telemetry.session": {"listen": [], "connect": [f"tcp/127.0.0.1:{port}"]},
                           "failsafe": {"gnss_timeout_s": 2.0}},
        vehicle_faults=[{"device": "gnss", "at_s": 3.0, "duration_s": 0.6, "after_arm": True}],
    )
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and any(r["alive"] for r in ground.rows()):
        time.sleep(0.1)
    seen["alive_after"] = [r["vehicle"] for r in ground.rows() if r["alive"]]
    done.set()
    watcher.join(2.0)
    ground.stop()
    return run, result, seen


def test_flight_completes_and_tracks(flight):
    _, result, _ = flight
    assert result["completed"] and not result["crashed"], result
    assert result["phase"] == "done" and result["failsafe_reason"] is None
    assert result["tracking_position_rmse_m"] < 0.10
    assert result["estimation_position_rmse_m"] < 0.05


def test_gnss_unplugged_mid_flight_is_survived_without_restart(flight):
    run, result, _ = flight
    import json

    status = json.loads(run.summary.read_text())
    vehicle = json.loads(run.truth.with_suffix(".json").read_text())
    kinds = [e["event"] for e in vehicle["events"]]
    assert "unplug" in kinds and "replug" in kinds, kinds
    assert status["links"]["gnss"]["counters"]["reconnects"] >= 1
    assert result["phase"] == "done"


def test_ground_station_sees_state_and_departure(flight):
    _, _, seen = flight
    assert seen["rates"], "the ground never saw the vehicle"
    rates = sorted(seen["rates"])
    assert 25.0 < rates[len(rates) // 2] < 75.0  # state_hz = 50
    assert seen["alive_after"] == []


def test_replay_reproduces_estimates_setpoints_and_decisions_exactly(flight):
    run, _, _ = flight
    res = replay_service(run.recording)
    assert res.estimates > 1000 and res.setpoints > 500 and res.decisions >= 6
    assert res.identical and res.exact == res.estimates, res.first_divergence
    assert res.decisions_exact == res.decisions
    assert res.setpoints_exact == res.setpoints


def test_inspect_reads_the_recording(flight):
    run, _, _ = flight
    summary = inspect_path(run.recording)
    assert summary["format"] == "mcap"
    assert summary["estimates"] > 1000
