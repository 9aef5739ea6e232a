"""MAVLink routing through the companion's FC link (issue 14 item 2): a ground station on a
forward endpoint sees the FC and reads its parameters, the FC's frames reach it without loss,
and it cannot command the vehicle while the companion flies (links/forward.py). Loopback
only; the real-PX4 test skips without ``../shared/px4-sitl``."""
from __future__ import annotations

import hashlib
import socket
import struct
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from links import FcLink, FcLinkConfig, ForwardConfig, Forwarder, advance_signing, enable_signing, parse_endpoint
from conftest import wait_for

KEY = hashlib.sha256(b"agile-companion forward key").digest()


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pack(msg, system: int = 255, component: int = 190, key: bytes | None = None) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        enable_signing(mav, key, 1)
        advance_signing(mav, 10**12)
    return msg.pack(mav)


def arm(target: int = 1):
    return mavlink.MAVLink_command_long_message(target, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0,
                                                0)


def request_message(msg_id: int):
    return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0)


def set_interval(msg_id: int, hz: float):
    return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0,
                                                0, 0, 0, 0)


def param_read(name: str = "MAV_SYS_ID"):
    return mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1)


class Harness:
    """A ``Forwarder`` on a ``udpin`` endpoint with a fake FC: what reaches the FC is kept."""

    def __init__(self, flying: bool = False, signing: bool = False, **config) -> None:
        self.port = free_port()
        self.to_fc: list[bytes] = []
        self.flying = flying
        self.fwd = Forwarder(ForwardConfig(endpoints=(f"udpin://127.0.0.1:{self.port}",), **config),
                             self._write, lambda: self.flying, signing=signing)
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind(("127.0.0.1", 0))
        self.gcs.settimeout(2.0)

    def _write(self, frame: bytes) -> bool:
        self.to_fc.append(frame)
        return True

    def send(self, *frames: bytes) -> None:
        for f in frames:
            self.gcs.sendto(f, ("127.0.0.1", self.port))

    def __enter__(self) -> "Harness":
        self.fwd.start()
        return self

    def __exit__(self, *exc) -> None:
        self.fwd.stop()
        self.gcs.close()


def test_endpoint_strings_like_mavlink_router():
    assert parse_endpoint("udpout://127.0.0.1:14550").kind == "udpout"
    assert parse_endpoint("udpin://0.0.0.0:14551").kind == "udpin"
    assert (parse_endpoint("tcpin://:5760").kind, parse_endpoint("tcpin://:5760").address) == ("tcpin", "0.0.0.0:5760")
    assert parse_endpoint("tcp://10.0.0.2:5760").kind == "tcp"
    with pytest.raises(ValueError, match="serial"):
        ForwardConfig(endpoints=("/dev/ttyUSB0",))
    with pytest.raises(ValueError, match="port"):
        ForwardConfig(endpoints=("udpout://127.0.0.1:0",))


def test_gcs_frames_pass_as_they_are_and_commands_are_refused_in_flight():
    """On the ground everything but stream-rate requests reaches the FC, byte for byte. While
    the companion flies: arming, SET_MODE, PARAM_SET, setpoints refused (counted), read-only
    requests and parameter reads still pass."""
    with Harness() as h:
        ground = [pack(arm()), pack(param_read()), pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))]
        h.send(*ground, pack(set_interval(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 10)))
        assert wait_for(lambda: len(h.to_fc) == 3)
        assert h.to_fc == ground
        h.flying = True
        h.to_fc.clear()
        refused = [arm(), mavlink.MAVLink_set_mode_message(1, 1, 6 << 16),
                   mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 1.0, 9),
                   mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, (1, 0, 0, 0), 0, 0, 0, 0.5),
                   mavlink.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0)]
        passed = [pack(request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)), pack(param_read())]
        h.send(*(pack(m) for m in refused), *passed)
        assert wait_for(lambda: len(h.to_fc) == 2)
        time.sleep(0.1)
        assert h.to_fc == passed
        c = h.fwd.health()["counters"]
        assert c["gcs_refused"] == len(refused) and c["gcs_stream_refused"] == 1 and c["to_fc"] == 5


def test_commands_in_flight_when_configured():
    with Harness(flying=True, allow_commands_in_flight=True) as h:
        h.send(pack(arm()))
        assert wait_for(lambda: len(h.to_fc) == 1)


def test_signed_fc_link_needs_a_signed_gcs():
    """With the FC link signed, unsigned GCS frames are dropped here (PX4 would drop them);
    signed ones go on unchanged, signature and all, for PX4 to check."""
    with Harness(signing=True) as h:
        signed = pack(param_read(), key=KEY)
        h.send(pack(param_read()), signed)
        assert wait_for(lambda: len(h.to_fc) == 1)
        assert h.to_fc == [signed] and h.fwd.health()["counters"]["gcs_unsigned"] == 1


def test_fc_frames_reach_udp_and_tcp_ground_stations():
    """FC frames go out to a udpin peer once it has spoken and to every TCP client; the TCP
    client's frames come back to the FC."""
    tcp_port = free_port(socket.SOCK_STREAM)
    to_fc: list[bytes] = []
    udp_port = free_port()
    fwd = Forwarder(ForwardConfig(endpoints=(f"udpin://127.0.0.1:{udp_port}", f"tcpin://127.0.0.1:{tcp_port}")),
                    lambda f: to_fc.append(f) or True, lambda: False)
    fwd.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.settimeout(2.0)
    tcp = socket.create_connection(("127.0.0.1", tcp_port), timeout=2.0)
    try:
        hb = pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        gcs.sendto(hb, ("127.0.0.1", udp_port))
        assert wait_for(lambda: fwd.health()["counters"]["peers"] == 2)
        frames = [pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), system=1, component=1)] * 3
        fwd.from_fc(frames)
        assert gcs.recv(2048) == b"".join(frames)
        got = b""
        while len(got) < len(b"".join(frames)):
            got += tcp.recv(2048)
        assert got == b"".join(frames)
        tcp.sendall(hb[:5])
        tcp.sendall(hb[5:] + hb)  # a stream: frames cut anywhere
        assert wait_for(lambda: len(to_fc) == 3)
        assert to_fc == [hb] * 3
    finally:
        tcp.close()
        gcs.close()
        fwd.stop()


def test_tcp_client_endpoint_connects_out_and_reconnects():
    """``tcp://`` connects out to a ground station's server, gets the FC's frames, and
    connects again after the server dropped it."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(5.0)
    fwd = Forwarder(ForwardConfig(endpoints=(f"tcp://127.0.0.1:{server.getsockname()[1]}",), reconnect_s=0.1),
                    lambda f: True, lambda: False)
    fwd.start()
    try:
        hb = pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), system=1, component=1)
        for _ in range(2):
            conn, _ = server.accept()
            conn.settimeout(2.0)
            assert wait_for(lambda: fwd.health()["counters"]["peers"] == 1)
            fwd.from_fc([hb])
            assert conn.recv(2048) == hb
            conn.close()  # the forwarder notices on its next read and connects again
            assert wait_for(lambda: fwd.health()["counters"]["peers"] == 0)
    finally:
        fwd.stop()
        server.close()


def test_a_port_in_use_stops_the_start_and_a_forwarder_restarts():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        fwd = Forwarder(ForwardConfig(endpoints=("udpout://127.0.0.1:9", f"udpin://127.0.0.1:{port}")),
                        lambda f: True, lambda: False)
        with pytest.raises(OSError, match=f"udpin:127.0.0.1:{port}"):
            fwd.start()
    with Harness() as h:
        h.fwd.stop()
        h.fwd.start()
        h.send(pack(param_read()))
        assert wait_for(lambda: len(h.to_fc) == 1)


class Gcs:
    """A pymavlink ground station listening on a UDP port (as QGroundControl on 14550),
    signing with ``key`` if given."""

    def __init__(self, port: int, key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self._key = key
        self.counts: dict[str, int] = {}
        self.params: dict[str, float] = {}
        self.heartbeat: tuple[int, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if self._key is not None and self.conn.mav.signing.secret_key is None:
                # After the first message: mavutil replaces its encoder when it switches to
                # MAVLink 2 on the first v2 frame, dropping any signing set up before.
                self.conn.setup_signing(self._key, sign_outgoing=True, link_id=5)
            name = msg.get_type()
            self.counts[name] = self.counts.get(name, 0) + 1
            if name == "HEARTBEAT" and msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                self.heartbeat = (msg.get_srcSystem(), msg.get_srcComponent())
            elif name == "PARAM_VALUE":
                value = msg.param_value
                if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32:  # PX4 sends the int's bytes in the float
                    value = struct.unpack("<i", struct.pack("<f", value))[0]
                self.params[msg.param_id] = value

    def read_param(self, name: str, target: tuple[int, int], timeout: float = 5.0) -> float | None:
        for _ in range(3):  # PARAM_REQUEST_READ has no ack: ask again, like a GCS
            self.conn.mav.param_request_read_send(target[0], target[1], name.encode(), -1)
            if wait_for(lambda: name in self.params, timeout / 3):
                return self.params[name]
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.conn.close()


def test_gcs_through_the_companion_against_the_virtual_vehicle():
    """A pymavlink GCS on the forward endpoint sees the FC's heartbeat and reads a parameter
    through the companion; and no frame the link accepted is lost on the way to it with
    HIGHRES_IMU at 400 Hz and ATTITUDE_QUATERNION at 100 Hz (counts compared over the run)."""
    virtual = pytest.importorskip("sitl.virtual")
    from sitl import SimConfig
    from sitl.virtual_mavlink import MavlinkPortConfig

    fc_port, gcs_port, other = free_port(), free_port(), free_port()
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{fc_port}",
                               forward=ForwardConfig(endpoints=(f"udpout://127.0.0.1:{gcs_port}",))), lambda c: None)
    vehicle = virtual.VirtualVehicle(SimConfig(), virtual.VirtualVehicleConfig(
        companion=MavlinkPortConfig(local_port=0, remote_port=fc_port),
        gcs=MavlinkPortConfig(local_port=0, remote_port=other, profile="normal")))
    gcs = Gcs(gcs_port)
    link.start()
    vehicle.start()
    try:
        assert wait_for(lambda: gcs.heartbeat is not None, 10.0)
        assert gcs.read_param("MAV_SYS_ID", gcs.heartbeat) == 1.0
        assert wait_for(lambda: link.rates_hz["imu"] > 350 and link.rates_hz["attitude"] > 80, 10.0)
        time.sleep(5.0)
    finally:
        vehicle.stop()
        time.sleep(0.5)  # what is in flight drains
        link.stop()
        gcs.close()
    accepted = link.decoder.message_counts
    fwd = link.health()["forward"]["counters"]
    print(f"accepted IMU {accepted['HIGHRES_IMU']} att {accepted['ATTITUDE_QUATERNION']}; GCS got IMU "
          f"{gcs.counts.get('HIGHRES_IMU')} att {gcs.counts.get('ATTITUDE_QUATERNION')}; forwarder {fwd}")
    assert fwd["dropped"] == 0 and fwd["send_errors"] == 0
    for name in ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "HEARTBEAT"):
        assert gcs.counts.get(name) == accepted[name], name
    assert fwd["to_fc"] >= 1 and fwd["gcs_refused"] == 0


def test_gcs_through_the_companion_against_real_px4(px4):
    """The same against PX4: the GCS sees PX4's heartbeat and reads its MAV_SYS_ID (instance
    N has system id N + 1) through the companion's link."""
    gcs_port = free_port()
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{px4.ports.offboard_remote}",
                               forward=ForwardConfig(endpoints=(f"udpout://127.0.0.1:{gcs_port}",))), lambda c: None)
    gcs = Gcs(gcs_port)
    link.start()
    try:
        assert wait_for(lambda: gcs.heartbeat is not None, 30.0)
        assert gcs.read_param("MAV_SYS_ID", gcs.heartbeat, timeout=9.0) == px4.ports.instance + 1
        assert link.health()["forward"]["counters"]["dropped"] == 0
    finally:
        link.stop()
        gcs.close()
