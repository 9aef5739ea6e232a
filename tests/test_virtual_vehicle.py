"""The virtual vehicle on real wires: plain pymavlink over loopback UDP, NMEA and magnetometer
lines on its ptys, unplugging, the truth log and the ``python -m sitl.virtual`` entry.

Every vehicle binds free ports and sends to this test's own sockets, so parallel runs do
not clash; every wait has a timeout. Rates are checked on the FC's timestamps (simulated
time), not on wall-clock arrival, so a loaded machine does not fail them.
"""
from __future__ import annotations

import collections
import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pynmea2
import pytest
import serial
from pymavlink.dialects.v20 import common as mavlink

from estimator import quaternion as quat
from links import MagDecoderConfig, nmea_checksum, px4_mode_name
from links.frames import q_enu_flu_to_ned_frd
from sitl import SimConfig, hover_throttle
from sitl.fc import FcMode
from sitl.virtual import DeviceFault, VirtualVehicle, VirtualVehicleConfig
from sitl.virtual_mavlink import MavlinkPortConfig, Px4AutoMode, Px4MainMode

ROOT = Path(__file__).resolve().parents[1]
PX4_DIR = ROOT.parent / "shared" / "px4-sitl"


class Client:
    """A MAVLink peer on its own loopback UDP port (what a companion or GCS would be)."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.mav.robust_parsing = True
        self.vehicle_addr: tuple[str, int] | None = None
        self.target_system = 1
        self.setpoint: tuple[float, float, float, float] | None = None
        self._last_setpoint = 0.0
        self.backlog: collections.deque = collections.deque()

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.vehicle_addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def poll(self) -> list:
        """Messages received within one short timeout; streams the setpoint at 50 Hz."""
        now = time.monotonic()
        if self.setpoint is not None and now - self._last_setpoint >= 0.02:
            roll, pitch, yaw, thrust = self.setpoint
            self.send(mavlink.MAVLink_set_attitude_target_message(
                0, self.target_system, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
                roll, pitch, yaw, thrust))
            self._last_setpoint = now
        try:
            data, _ = self.sock.recvfrom(65536)
        except socket.timeout:
            return []
        return [m for m in self.mav.parse_buffer(data) or () if not isinstance(m, mavlink.MAVLink_bad_data)]

    def collect(self, seconds: float) -> list:
        """Everything received for ``seconds`` (the backlog of earlier waits included)."""
        end = time.monotonic() + seconds
        out, self.backlog = list(self.backlog), collections.deque()
        while time.monotonic() < end:
            out.extend(self.poll())
        return out

    def wait(self, kind: str, timeout: float = 5.0, cond=lambda m: True):
        """The next ``kind`` message satisfying ``cond``; what came before it is dropped,
        what came after it in the same datagram is kept for the next wait."""
        end = time.monotonic() + timeout
        while True:
            while self.backlog:
                m = self.backlog.popleft()
                if m.get_type() == kind and cond(m):
                    return m
            if time.monotonic() >= end:
                raise AssertionError(f"no {kind} matching within {timeout} s")
            self.backlog.extend(self.poll())

    def command_acks(self, command: int, *params: float, timeout: float = 3.0) -> list[int]:
        """The results of the COMMAND_ACKs for one command, the first within ``timeout``:
        PX4 acknowledges DO_SET_MODE twice (the second within ~10 ms: waited for 0.2 s)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(self.target_system, 1, command, 0, *p))
        results = [self.wait("COMMAND_ACK", timeout, lambda m: m.command == command).result]
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            try:
                results.append(self.wait("COMMAND_ACK", 0.2, lambda m: m.command == command).result)
            except AssertionError:
                pass
        return results

    def command(self, command: int, *params: float, timeout: float = 3.0) -> int:
        """The outcome of a command: its last acknowledgement."""
        return self.command_acks(command, *params, timeout=timeout)[-1]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fly_vehicle(tmp_path):
    """``fly_vehicle(**config)`` -> (vehicle, client): running, connected on the companion link."""
    made = []

    def make(**overrides):
        client, gcs = Client(), Client()
        overrides.setdefault("arm_ready_s", 0.2)
        config = VirtualVehicleConfig(
            companion=MavlinkPortConfig(local_port=0, remote_port=client.port),
            gcs=MavlinkPortConfig(local_port=0, remote_port=gcs.port, profile="normal"),
            gnss_pty=str(tmp_path / "gnss"), mag_pty=str(tmp_path / "mag"), **overrides,
        )
        vehicle = VirtualVehicle(SimConfig(), config)
        client.vehicle_addr = ("127.0.0.1", vehicle.ports["companion"]["local"])
        made.append((vehicle, client, gcs))
        vehicle.start()
        client.wait("HEARTBEAT")
        return vehicle, client

    yield make
    for vehicle, client, gcs in made:
        summary = vehicle.stop()
        client.close()
        gcs.close()
        assert not summary["counters"]["handler_errors"], summary["counters"].get("last_handler_error")


def test_config_loads_from_toml_tables():
    from companion.config import ConfigError, build

    table = {"companion": {"remote_port": 14541}, "faults": [{"device": "mag", "at_s": 3.0, "duration_s": 1.5}],
             "mag_axes": ["y", "x", "-z"]}
    config = build(VirtualVehicleConfig, table, "test")
    assert config.companion.remote_port == 14541 and config.companion.local_port == 14580
    assert config.gcs.remote_port == 14550 and config.gcs.profile == "normal"
    assert config.faults == (DeviceFault("mag", 3.0, 1.5),)
    with pytest.raises(ConfigError):
        build(VirtualVehicleConfig, {"mag_axes": ["x", "x", "z"]}, "test")


def test_heartbeat_and_autopilot_version(fly_vehicle):
    vehicle, client = fly_vehicle()
    hb = client.wait("HEARTBEAT")
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert px4_mode_name(hb.custom_mode) == "AUTO.LOITER"
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1

    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
        mavlink.MAV_RESULT_ACCEPTED
    version = client.wait("AUTOPILOT_VERSION")
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.flight_sw_version >> 24 == 1
    assert client.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
    # Parameters answer, so a client's parameter sync ends.
    client.send(mavlink.MAVLink_param_request_list_message(1, 1))
    first = client.wait("PARAM_VALUE")
    assert first.param_count >= 1


def test_message_interval_sets_imu_rate(fly_vehicle):
    vehicle, client = fly_vehicle()

    def imu_rate(msgs):
        t = np.array([m.time_usec for m in msgs if m.get_type() == "HIGHRES_IMU"]) * 1e-6
        return (len(t) - 1) / (t[-1] - t[0]), len(t)

    rate, _ = imu_rate(client.collect(1.0))
    assert rate == pytest.approx(50.0, rel=0.05)  # PX4's onboard-mode default
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 2500) == \
        mavlink.MAV_RESULT_ACCEPTED
    client.collect(0.1)
    rate, n = imu_rate(client.collect(1.0))
    assert rate == pytest.approx(400.0, rel=0.02)
    assert n > 200  # and they did arrive over about a wall second
    assert client.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU) == \
        mavlink.MAV_RESULT_ACCEPTED
    assert client.wait("MESSAGE_INTERVAL").interval_us == 2500
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1) == \
        mavlink.MAV_RESULT_ACCEPTED
    client.collect(0.1)
    assert not [m for m in client.collect(0.3) if m.get_type() == "HIGHRES_IMU"]


def test_imu_at_rest_reads_gravity_frd(fly_vehicle):
    vehicle, client = fly_vehicle()
    imu = [m for m in client.collect(1.0) if m.get_type() == "HIGHRES_IMU"]
    assert len(imu) >= 20
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in imu])
    gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu])
    assert np.mean(acc, axis=0) == pytest.approx([0.0, 0.0, -9.81], abs=0.08)
    assert np.max(np.abs(np.mean(gyro, axis=0))) < 0.01
    assert all(m.fields_updated == 0b111111 for m in imu)
    # time_usec is the FC's boot time of the sample: on the 400 Hz grid.
    assert all(m.time_usec % 2500 == 0 for m in imu)
    # Level, facing east (ENU yaw 0): in NED/FRD a 90° heading.
    att = client.wait("ATTITUDE_QUATERNION")
    q = np.array([att.q1, att.q2, att.q3, att.q4])
    assert abs(q @ q_enu_flu_to_ned_frd(np.array([1.0, 0.0, 0.0, 0.0]))) == pytest.approx(1.0, abs=1e-3)
    local = client.wait("LOCAL_POSITION_NED")
    assert (local.x, local.y, local.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert client.wait("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_arming_checks(fly_vehicle):
    vehicle, client = fly_vehicle(arm_ready_s=3.0)
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert client.command(arm, 1.0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # sensors not ready
    status = client.wait("SYS_STATUS")
    assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert client.command(arm, 2.0) == mavlink.MAV_RESULT_DENIED
    assert client.command(arm, 1.0, 21196) == mavlink.MAV_RESULT_ACCEPTED  # forced
    assert client.wait("HEARTBEAT", cond=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert client.command(arm, 0.0) == mavlink.MAV_RESULT_ACCEPTED
    client.wait("SYS_STATUS", timeout=5.0,
                cond=lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    assert client.command(arm, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    assert client.wait("HEARTBEAT", cond=lambda m: m.system_status == mavlink.MAV_STATE_ACTIVE)
    kinds = [e["event"] for e in vehicle.events]
    assert kinds.count("arm_refused") == 1 and kinds.count("arm") == 2 and kinds.count("disarm") == 1


def test_offboard_needs_a_setpoint_stream(fly_vehicle):
    vehicle, client = fly_vehicle()
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert client.command(set_mode, custom, Px4MainMode.OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    client.setpoint = (0.0, 0.0, 0.0, 0.0)
    client.collect(0.1)
    assert client.command(set_mode, custom, Px4MainMode.OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    client.wait("HEARTBEAT", cond=lambda m: px4_mode_name(m.custom_mode) == "OFFBOARD")
    assert client.command(set_mode, custom, Px4MainMode.POSCTL) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert client.command(set_mode, custom, Px4MainMode.AUTO, Px4AutoMode.LOITER) == mavlink.MAV_RESULT_ACCEPTED
    assert vehicle.sim.fc.mode == FcMode.HOLD


@pytest.fixture(params=["virtual", "px4"])
def autopilot(request, fly_vehicle, tmp_path):
    """(client, land_events) on the companion link of the virtual vehicle or of the real
    PX4 SITL (skipped without ``../shared/px4-sitl``), armed on the ground in AUTO.LOITER;
    ``land_events()``: how many NAV_LANDs the autopilot logged."""
    if request.param == "virtual":
        vehicle, client = fly_vehicle()
        client.wait("SYS_STATUS", cond=lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
        yield client, lambda: sum(e["event"] == "land_command" for e in vehicle.events)
        return
    if not (PX4_DIR / "bin" / "px4").is_file():
        pytest.skip(f"no PX4 SITL in {PX4_DIR}")
    from sitl.px4_sitl import Px4Sitl

    px4 = Px4Sitl(PX4_DIR, tmp_path / "px4")
    client = Client(px4.ports.offboard_remote)
    try:
        px4.start()
        px4.wait_ready(60.0)
        beat = client.wait("HEARTBEAT", timeout=10.0, cond=lambda m: m.autopilot == mavlink.MAV_AUTOPILOT_PX4)
        client.target_system = beat.get_srcSystem()
        client.vehicle_addr = ("127.0.0.1", px4.ports.offboard_local)
        assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
        yield client, lambda: px4.log.read_text().count("Landing at current position")
    finally:
        px4.stop()
        client.close()


def test_mode_commands_answered_as_px4_answers_them(autopilot):
    """The same client against the virtual vehicle and the real PX4 (the reference, measured
    on PX4 main 2026-03 SITL): DO_SET_MODE is acknowledged twice, ACCEPTED on receipt and
    then the outcome; armed, OFFBOARD is refused without a setpoint and accepted after one
    (an unmodified MAVSDK client sends one, then the command); every NAV_LAND is accepted
    and logged, repeats included."""
    client, land_events = autopilot
    set_mode, custom = mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert client.command_acks(set_mode, custom, Px4MainMode.OFFBOARD) == [
        mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
    client.setpoint = (0.0, 0.0, 0.0, 0.0)
    client.poll()  # exactly one setpoint, then the command
    client.setpoint = None
    assert client.command_acks(set_mode, custom, Px4MainMode.OFFBOARD) == [mavlink.MAV_RESULT_ACCEPTED] * 2
    client.setpoint = (0.0, 0.0, 0.0, 0.0)
    client.wait("HEARTBEAT", timeout=3.0, cond=lambda m: px4_mode_name(m.custom_mode) == "OFFBOARD")
    client.setpoint = None
    for _ in range(3):
        assert client.command_acks(mavlink.MAV_CMD_NAV_LAND) == [mavlink.MAV_RESULT_ACCEPTED]
    client.wait("HEARTBEAT", timeout=3.0, cond=lambda m: px4_mode_name(m.custom_mode) == "AUTO.LAND")
    assert land_events() == 3


def test_climb_then_offboard_loss_failsafe_lands_and_disarms(fly_vehicle, tmp_path):
    truth_out = tmp_path / "truth.npz"
    vehicle, client = fly_vehicle(truth_out=str(truth_out))
    hover = hover_throttle(SimConfig())
    client.setpoint = (0.0, 0.0, 0.0, hover + 0.08)
    client.collect(1.2)
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                          Px4MainMode.OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    z = [m.z for m in client.collect(1.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert z[-1] < z[0] - 0.05  # climbing: NED z decreasing
    client.wait("LOCAL_POSITION_NED", timeout=5.0, cond=lambda m: m.z < -1.2)
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    client.setpoint = None  # the companion goes silent: COM_OF_LOSS_T later the FC lands
    client.wait("HEARTBEAT", timeout=3.0,
                cond=lambda m: px4_mode_name(m.custom_mode) == "AUTO.LAND")
    client.wait("EXTENDED_SYS_STATE", timeout=1.0, cond=lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_LANDING)
    client.wait("HEARTBEAT", timeout=8.0, cond=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert client.wait("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert not vehicle.sim.crashed

    t_stop = time.monotonic()
    summary = vehicle.stop()
    log = np.load(truth_out)
    assert set(log.files) == {"t", "p", "v", "q", "armed", "mode"}
    assert np.diff(log["t"]) == pytest.approx(0.01, abs=1e-6)  # 100 Hz on the process clock
    assert 0.0 < t_stop - log["t"][-1] < 1.0
    assert log["p"][:, 2].max() > 1.2 and log["p"][-1, 2] == pytest.approx(0.0, abs=1e-3)
    assert log["armed"].any() and not log["armed"][-1]
    assert FcMode.OFFBOARD in log["mode"] and FcMode.LAND in log["mode"]
    sidecar = json.loads(truth_out.with_suffix(".json").read_text())
    kinds = [e["event"] for e in sidecar["events"]]
    assert kinds.index("arm") < kinds.index("failsafe") < kinds.index("disarm")
    assert sidecar["events"][kinds.index("disarm")]["reason"] == "touchdown"
    assert summary["counters"]["setpoints"] > 50


def test_takeoff_and_land_commands(fly_vehicle):
    vehicle, client = fly_vehicle()
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    client.wait("SYS_STATUS", cond=lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    home = client.wait("HOME_POSITION", timeout=3.0)
    # Take-off altitude AMSL (what MAVSDK sends): 1.5 m above home.
    target_alt = home.altitude * 1e-3 + 1.5
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, target_alt) == mavlink.MAV_RESULT_ACCEPTED
    client.wait("HEARTBEAT", cond=lambda m: px4_mode_name(m.custom_mode) == "AUTO.TAKEOFF")
    client.wait("EXTENDED_SYS_STATE", timeout=2.0, cond=lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF)
    client.wait("HEARTBEAT", timeout=5.0,
                cond=lambda m: px4_mode_name(m.custom_mode) == "AUTO.LOITER")
    client.collect(0.5)
    position = client.wait("GLOBAL_POSITION_INT")
    assert position.relative_alt * 1e-3 == pytest.approx(1.5, abs=0.15)  # holding there
    assert client.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
    client.wait("HEARTBEAT", timeout=8.0, cond=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def _read_lines(port: serial.Serial, prefix: bytes, n: int, timeout: float = 5.0) -> list[bytes]:
    end = time.monotonic() + timeout
    buf, lines = b"", []
    while len(lines) < n and time.monotonic() < end:
        buf += port.read(512)
        *complete, buf = buf.split(b"\r\n")
        lines.extend(line for line in complete if line.startswith(prefix))
    assert len(lines) >= n, f"only {len(lines)} {prefix!r} lines in {timeout} s"
    return lines


def test_nmea_and_magnetometer_lines_on_the_ptys(fly_vehicle):
    start, yaw = (2.0, -1.0, 0.0), 0.5
    vehicle, client = fly_vehicle(start_position=start, start_yaw=yaw)
    frame = SimConfig().gnss.frame
    with serial.Serial(vehicle.pty_paths["gnss"], 115200, timeout=0.1) as gnss:
        lines = _read_lines(gnss, b"$GNGGA", 3)
    positions = []
    for line in lines:
        gga = pynmea2.parse(line.decode())
        assert gga.gps_qual == 4 and gga.num_sats == "20"
        lla = np.array([math.radians(gga.latitude), math.radians(gga.longitude), gga.altitude])
        positions.append(frame.to_enu(lla))
    assert np.mean(positions, axis=0) == pytest.approx(start, abs=0.04)  # 1 cm noise

    field_enu = SimConfig().mag.earth_field
    expected_flu = quat.rotate_inverse(quat.exp(np.array([0.0, 0.0, yaw])), field_enu)
    with serial.Serial(vehicle.pty_paths["mag"], 115200, timeout=0.1) as mag:
        lines = _read_lines(mag, b"$PCMAG", 3, timeout=6.0)
    fields = []
    for line in lines:
        body, checksum = line[1:].decode().split("*")
        assert checksum == nmea_checksum(body)
        fields.append([float(v) for v in body.split(",")[2:5]])
    # The sensor is mounted FRD: y and z flipped with respect to the body FLU field, which the
    # companion's decoder configured with the same axes undoes.
    assert np.mean(fields, axis=0) == pytest.approx(expected_flu * [1.0, -1.0, -1.0], abs=0.12)
    body = MagDecoderConfig(axes=vehicle.config.mag_axes).matrix @ np.mean(fields, axis=0)
    assert body == pytest.approx(expected_flu, abs=0.12)


def test_unplug_and_replug_gnss(fly_vehicle):
    vehicle, client = fly_vehicle()
    path = Path(vehicle.pty_paths["gnss"])
    port = serial.Serial(str(path), 115200, timeout=0.1)
    _read_lines(port, b"$GNGGA", 1)
    vehicle.unplug("gnss")
    end = time.monotonic() + 3.0
    with pytest.raises(serial.SerialException):
        while time.monotonic() < end:
            port.read(512)  # raises once the device has gone
    port.close()
    assert not path.exists()
    vehicle.replug("gnss")
    end = time.monotonic() + 3.0
    while not path.exists() and time.monotonic() < end:
        time.sleep(0.01)
    with serial.Serial(str(path), 115200, timeout=0.1) as port:
        _read_lines(port, b"$GNGGA", 1)
    assert [e["event"] for e in vehicle.events if e["event"] in ("unplug", "replug")] == ["unplug", "replug"]
    assert vehicle.devices["gnss"].counters["unplugs"] == 1


def test_scheduled_mag_unplug(fly_vehicle):
    vehicle, client = fly_vehicle(faults=(DeviceFault("mag", at_s=0.5, duration_s=0.5),))
    path = Path(vehicle.pty_paths["mag"])
    end = time.monotonic() + 5.0
    seen_gone = False
    while time.monotonic() < end and not (seen_gone and path.exists()):
        seen_gone |= not path.exists()
        client.collect(0.02)
    assert seen_gone and path.exists()
    unplug, replug = (e for e in vehicle.events if e["event"] in ("unplug", "replug"))
    assert unplug["sim_t"] == pytest.approx(0.5, abs=1e-9) and replug["sim_t"] == pytest.approx(1.0, abs=1e-9)


def test_module_entry_prints_ports_and_stops_on_sigterm(tmp_path):
    sink = Client()
    status, truth = tmp_path / "status.json", tmp_path / "truth.npz"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.virtual", "--companion-port", str(sink.port), "--gcs-port", str(sink.port),
         "--companion-local-port", "0", "--gcs-local-port", "0", "--gnss-pty", str(tmp_path / "gnss"),
         "--mag-pty", str(tmp_path / "mag"), "--status-out", str(status), "--truth-out", str(truth)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    out = ""
    try:
        # Normally ~2 s; a numba cache invalidated by an edited kernel recompiles first.
        end = time.monotonic() + 90.0
        while not status.exists():
            assert proc.poll() is None and time.monotonic() < end, "vehicle did not come up"
            time.sleep(0.05)
        info = json.loads(status.read_text())
        assert info["ptys"]["gnss"] == str(tmp_path / "gnss") and Path(info["ptys"]["gnss"]).is_symlink()
        assert sink.wait("HEARTBEAT", timeout=10.0).autopilot == mavlink.MAV_AUTOPILOT_PX4
        # A sensor message proves simulated time has run (the first heartbeat goes out before).
        sink.wait("HIGHRES_IMU", timeout=10.0)
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15.0)
    except (AssertionError, subprocess.TimeoutExpired) as e:
        proc.kill()
        raise AssertionError(f"{e}\nvehicle output:\n{proc.communicate()[0]}") from e
    finally:
        sink.close()
    assert proc.returncode == 0, out
    assert f"-> 127.0.0.1:{sink.port}" in out and str(tmp_path / "gnss") in out
    assert np.load(truth)["t"].size > 0
    assert not (tmp_path / "gnss").exists()
