"""The service process killed mid-flight: the FC's offboard-loss failsafe lands the vehicle,
and a service restarted while the vehicle is still armed refuses to fly it."""
import json
import os
import signal
import time

import pytest

from companion.loopback import Loopback, LoopbackRun

pytestmark = pytest.mark.slow


def _wait_for_line(path, text, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return True
        time.sleep(0.1)
    return False


def test_killed_service_hands_over_to_the_fc_and_a_restart_does_not_resume(tmp_path):
    run = LoopbackRun(tmp_path)
    loop = Loopback("hover", 1, run)
    try:
        loop.start_vehicle()
        first = loop.start_service(recording=tmp_path / "first.mcap", summary=tmp_path / "first.json")
        assert _wait_for_line(tmp_path / "service.log", "flying", 90.0), (tmp_path / "service.log").read_text()
        time.sleep(1.0)
        os.kill(first.pid, signal.SIGKILL)
        first.wait(10.0)
        # Restarted at once (systemd's Restart=on-failure): the vehicle is still in the air.
        loop.start_service()
        code = loop.wait_service(60.0)
    finally:
        loop.stop()
    status = json.loads(run.summary.read_text())
    assert code == 1 and status["phase"] == "failsafe"
    assert "never ended" in status["failsafe_reason"]
    assert status["counters"]["setpoints"] == 0 and status["counters"]["commands"] == 0
    events = [e["event"] for e in loop.vehicle_summary()["events"]]
    # Armed once; the FC lost the setpoint stream, landed by itself and disarmed; nobody
    # armed it again.
    assert events.count("arm") == 1, events
    assert "failsafe" in events and events[-1] == "disarm", events
    assert (tmp_path / "flight-in-progress.json").exists()
    # The first recording, cut by SIGKILL, is still readable up to its last flush.
    from companion.recording import read_recording

    reader = read_recording(tmp_path / "first.mcap")
    assert sum(1 for _ in reader) > 100
