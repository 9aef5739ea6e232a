"""MAVLink 2 signing on the FC link (issue 6, security): the key file, the FcLink flying the
virtual vehicle with the key on both sides, and clients without the key, with the wrong
key or replaying a captured command refused by the vehicle — over loopback UDP on free
ports, each wait bounded."""
from __future__ import annotations

import base64
import dataclasses
import json
import logging
import os
import socket
import stat
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from estimator.measurements import ImuSample
from links import ForwardConfig
from links.fc import FcLink, FcLinkConfig
from links import SigningKeyError, advance_signing, enable_signing, load_signing_key, signing_timestamp
from sitl import SimConfig
from sitl.virtual import VirtualVehicle, VirtualVehicleConfig
from sitl.virtual_mavlink import MavlinkPortConfig

KEY = bytes.fromhex("c0ffee" * 10 + "0b0e")
WRONG = bytes(reversed(KEY))


def write_key(path, key: bytes = KEY, mode: int = 0o600, raw: bool = False):
    path.write_bytes(key if raw else key.hex().encode() + b"\n")
    os.chmod(path, mode)
    return path


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float = 5.0, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def forms_of(key: bytes) -> list:
    """The ways a key could leak into text: hex either case, base64, the bytes' repr."""
    return [key.hex(), key.hex().upper(), base64.b64encode(key).decode(), repr(key)[2:-1], str(list(key))[1:-1]]


# --- the key file --------------------------------------------------------------------------

@pytest.mark.parametrize("content", [KEY.hex(), KEY.hex() + "\n", KEY.hex().upper(), " ".join(
    f"{b:02x}" for b in KEY), KEY])
def test_key_file_forms(tmp_path, content):
    path = tmp_path / "key"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    os.chmod(path, 0o600)
    assert load_signing_key(path) == KEY


@pytest.mark.parametrize("case", ["missing", "world_readable", "group_readable", "group_writable", "directory",
                                  "fifo", "short", "long", "not_hex", "empty"])
def test_unusable_key_files_are_refused_without_quoting_them(tmp_path, case):
    path = tmp_path / "key"
    if case == "directory":
        path.mkdir(mode=0o700)
    elif case == "fifo":
        os.mkfifo(path, 0o600)  # opening it for reading must not wait for a writer
    elif case != "missing":
        content = {"short": KEY[:31], "long": KEY.hex().encode() * 2, "not_hex": b"z" * 64, "empty": b""}.get(
            case, KEY.hex().encode())
        write_key(path, content, raw=True,
                  mode={"world_readable": 0o644, "group_readable": 0o640, "group_writable": 0o620}.get(case, 0o600))
    t0 = time.monotonic()
    with pytest.raises(SigningKeyError) as e:
        load_signing_key(path)
    assert time.monotonic() - t0 < 1.0
    message = str(e.value)
    assert str(path) in message and not any(f in message for f in forms_of(KEY))
    if case.endswith(("readable", "writable")):
        assert "chmod 600" in message


def test_a_world_readable_key_stops_the_link_and_the_vehicle_at_start(tmp_path):
    path = write_key(tmp_path / "key", mode=0o644)
    with pytest.raises(SigningKeyError, match="group or others"):
        FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{free_udp_port()}", signing_key_file=str(path)),
               lambda chunk: None)
    with pytest.raises(SigningKeyError, match="group or others"):
        VirtualVehicle(SimConfig(), VirtualVehicleConfig(signing_key_file=str(path)))
    os.chmod(path, stat.S_IRUSR)
    FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{free_udp_port()}", signing_key_file=str(path)),
           lambda chunk: None)


# --- against the virtual vehicle ---------------------------------------------------------------

class Client:
    """A MAVLink peer on its own UDP port, optionally signing with a key; keeps every
    datagram it sends (for replaying them)."""

    def __init__(self, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.key = key
        if key is not None:
            enable_signing(self.mav, key, 3)
        self.vehicle: tuple[str, int] | None = None
        self.sent: list[bytes] = []

    def send(self, msg) -> bytes:
        if self.key is not None:
            advance_signing(self.mav, signing_timestamp(time.time()))
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sendraw(data)
        self.sent.append(data)
        return data

    def sendraw(self, data: bytes) -> None:
        self.sock.sendto(data, self.vehicle)

    def messages(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            out += [m for m in self.parser.parse_buffer(data) or () if not isinstance(m, mavlink.MAVLink_bad_data)]
        return out

    def arm(self, seconds: float = 1.5) -> list:
        """ARM_DISARM(1); the COMMAND_ACKs for it received within ``seconds``."""
        self.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                                       0, 0, 0))
        return [m for m in self.messages(seconds) if m.get_type() == "COMMAND_ACK"
                and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def vehicle_for(tmp_path):
    """``vehicle_for(client, key_file)``: a running vehicle whose companion link sends to
    ``client`` (as PX4 SITL sends to 14540), enforcing the key of ``key_file`` (or none)."""
    made = []

    def make(client_port: int, key_file=None) -> VirtualVehicle:
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", 0))
        vehicle = VirtualVehicle(SimConfig(), VirtualVehicleConfig(
            companion=MavlinkPortConfig(local_port=0, remote_port=client_port),
            gcs=MavlinkPortConfig(local_port=0, remote_port=gcs.getsockname()[1], profile="normal"),
            gnss_pty=str(tmp_path / f"gnss{len(made)}"), mag_pty=str(tmp_path / f"mag{len(made)}"),
            arm_ready_s=0.2, signing_key_file=None if key_file is None else str(key_file)))
        made.append((vehicle, gcs))
        vehicle.start()
        return vehicle

    yield make
    for vehicle, gcs in made:
        vehicle.stop()
        gcs.close()


def test_signed_link_arms_offboards_and_streams_the_vehicle(tmp_path, vehicle_for, caplog):
    """The key on both sides: 400 Hz IMU after the interval request, arming, OFFBOARD on a
    setpoint stream, setpoints flown; every frame both ways signed and verified; and the
    key in no log, config dump, repr, health or status."""
    caplog.set_level(logging.DEBUG)
    key_file = write_key(tmp_path / "key")
    port = free_udp_port()
    chunks = []
    config = FcLinkConfig(connection=f"udpin://127.0.0.1:{port}", heartbeat_timeout_s=1.5,
                          signing_key_file=str(key_file))
    link = FcLink(config, chunks.append)
    vehicle = vehicle_for(port, key_file)
    streaming = threading.Event()

    def stream():
        while streaming.is_set():
            link.send_rates(np.zeros(3), 0.2)
            time.sleep(0.02)

    streamer = threading.Thread(target=stream, daemon=True)
    link.start()
    try:
        assert wait_for(lambda: link.connected and link.mode == "AUTO.LOITER", timeout=10.0)
        n0 = len(chunks)
        assert wait_for(lambda: sum(isinstance(m, ImuSample) for c in chunks[n0:] for m in c.measurements) > 400,
                        timeout=10.0)
        t = np.array([m.t for c in chunks[n0:] for m in c.measurements if isinstance(m, ImuSample)][-400:])
        assert np.median(np.diff(t)) == pytest.approx(1 / 400, rel=0.01)
        assert link.arm() and link.wait_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3.0) == mavlink.MAV_RESULT_ACCEPTED
        streaming.set()
        streamer.start()
        time.sleep(1.3)  # PX4 wants the stream alive for a second before OFFBOARD
        assert link.start_offboard() and link.wait_ack(mavlink.MAV_CMD_DO_SET_MODE, 3.0) == mavlink.MAV_RESULT_ACCEPTED
        assert wait_for(lambda: link.mode == "OFFBOARD" and link.armed)
        assert link.disarm(force=True) and wait_for(lambda: not link.armed)
        c = link.counters
        assert c["signed"] == c["frames"] > 1000 and c["unsigned"] == c["bad_signature"] == c["replayed"] == 0
        status = vehicle.status()
        rx = status["links"]["companion"]
        assert rx["rx_messages"] > 100 and rx["rx_unsigned"] == rx["rx_bad_signature"] == rx["rx_replayed"] == 0
        assert vehicle.counters["setpoints"] > 20 and status["signing"]
        health = link.health()
        assert health["signing"] is True
        dumps = [repr(config), json.dumps(dataclasses.asdict(config)), json.dumps(health, default=str),
                 repr(link.decoder), repr(link.decoder._verifier), json.dumps(status, default=str),
                 repr(vehicle.config), caplog.text]
        for text in dumps:
            assert not any(f in text for f in forms_of(KEY))
        assert str(key_file) in repr(config)  # the path is the configuration
    finally:
        streaming.clear()
        link.stop()


@pytest.mark.parametrize("who", ["no key", "wrong key"])
def test_clients_without_the_key_cannot_arm_or_fly_it(tmp_path, vehicle_for, who):
    """A client on the port the vehicle sends to, unsigned or signing with another key:
    it sees the (signed) telemetry, but its ARM gets no ACK, its setpoints move nothing,
    and the vehicle stays disarmed; every refusal counted."""
    client = Client(None if who == "no key" else WRONG)
    vehicle = vehicle_for(client.port, write_key(tmp_path / "key"))
    client.vehicle = ("127.0.0.1", vehicle.ports["companion"]["local"])
    try:
        assert any(m.get_type() == "HEARTBEAT" for m in client.messages(1.0))
        time.sleep(0.3)  # past arm_ready_s
        assert client.arm() == []
        for _ in range(30):
            client.send(mavlink.MAVLink_set_attitude_target_message(
                0, 1, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0, 0, 0], 0.0, 0.0, 0.0, 0.9))
            time.sleep(0.01)
        client.send(mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16))
        assert client.arm() == []
        rx = vehicle.status()["links"]["companion"]
        refused = rx["rx_unsigned"] if who == "no key" else rx["rx_bad_signature"]
        assert refused == len(client.sent) and rx["rx_messages"] == 0
        assert vehicle.counters["setpoints"] == 0 and not vehicle.counters["commands"]
        assert not vehicle.truth_log()["armed"].any()
        # Nor can it take the telemetry elsewhere: the peer moves only on a verified message.
        other = Client(client.key)
        other.vehicle = client.vehicle
        other.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        time.sleep(0.2)
        assert vehicle.ports["companion"]["remote"] == ["127.0.0.1", client.port]
        other.close()
    finally:
        client.close()


def test_a_replayed_signed_command_is_refused(tmp_path, vehicle_for):
    """A captured, correctly signed ARM sent again after a disarm: refused as a replay."""
    client = Client(KEY)
    vehicle = vehicle_for(client.port, write_key(tmp_path / "key"))
    client.vehicle = ("127.0.0.1", vehicle.ports["companion"]["local"])
    try:
        time.sleep(0.4)  # past arm_ready_s
        acks = client.arm()
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] and acks[0].get_msgbuf()[2] & 1  # signed
        captured = client.sent[-1]
        client.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0,
                                                         0, 0, 0))
        acks = [m for m in client.messages(1.0) if m.get_type() == "COMMAND_ACK"]  # the disarm's
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] and not vehicle.sim.fc.armed
        client.sendraw(captured)
        acks = [m for m in client.messages(1.0) if m.get_type() == "COMMAND_ACK"]
        assert acks == [] and not vehicle.sim.fc.armed
        assert vehicle.status()["links"]["companion"]["rx_replayed"] == 1
    finally:
        client.close()


def test_a_link_with_the_key_ignores_an_fc_that_does_not_sign(tmp_path, vehicle_for):
    """Spoofed or unsigned FC traffic never reaches the estimator: the link stays waiting."""
    port = free_udp_port()
    chunks = []
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{port}", signing_key_file=str(
        write_key(tmp_path / "key"))), chunks.append)
    vehicle_for(port, None)
    link.start()
    try:
        assert wait_for(lambda: link.counters["unsigned"] > 50, timeout=5.0)
        assert link.health()["state"] == "waiting" and link.target is None
        assert not any(c.measurements for c in chunks)
    finally:
        link.stop()


def test_a_gcs_through_a_signed_link_must_sign_too(tmp_path, vehicle_for):
    """Signed FC link with a forward endpoint: a GCS holding the key reads a parameter through
    the companion (its frames reach the vehicle as it signed them, and the vehicle verifies
    them); an unsigned GCS's frames are dropped by the companion, counted."""
    from test_forward import Gcs

    key_file = write_key(tmp_path / "key")
    port, signed_port, unsigned_port = free_udp_port(), free_udp_port(), free_udp_port()
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{port}", signing_key_file=str(key_file),
                               forward=ForwardConfig(endpoints=(f"udpout://127.0.0.1:{signed_port}",
                                                                f"udpout://127.0.0.1:{unsigned_port}"))),
                  lambda chunk: None)
    vehicle = vehicle_for(port, key_file)
    signed, unsigned = Gcs(signed_port, key=KEY), Gcs(unsigned_port)
    link.start()
    try:
        assert wait_for(lambda: signed.heartbeat is not None, 10.0)
        assert signed.read_param("MAV_SYS_ID", signed.heartbeat) == 1.0
        # Every FC frame goes to both endpoints: ask for a parameter only this one asks for.
        assert unsigned.read_param("COM_OF_LOSS_T", (1, 1), timeout=1.5) is None
        fwd = link.health()["forward"]["counters"]
        assert fwd["gcs_unsigned"] >= 3 and fwd["to_fc"] >= 1
        rx = vehicle.status()["links"]["companion"]
        assert rx["rx_unsigned"] == rx["rx_bad_signature"] == 0
    finally:
        link.stop()
        signed.close()
        unsigned.close()
