"""The FC link: connection strings, MAVLink decoding and time mapping, and a live link
against a minimal fake PX4 over loopback UDP (and a serial pty that vanishes)."""
from __future__ import annotations

import logging
import os
import pty
import select
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from estimator import quaternion as quat
from estimator.measurements import AttitudeSample, ImuSample
from links.base import Chunk
from links.fc import FcLink, FcLinkConfig
from links.fc_connection import parse_connection
from links import (PX4_MODES, CommandAck, FcClock, FcClockConfig, FcDecoder, FcDecoderConfig, FcLocalPosition,
                   FcStatus, FcText, px4_custom_mode, px4_mode_name)
from links.frames import q_ned_frd_to_enu_flu

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"

OFFBOARD = px4_custom_mode(6)
LOITER = px4_custom_mode(4, 3)
LAND = px4_custom_mode(4, 6)


# --- helpers ---------------------------------------------------------------------------

class Encoder:
    """Packs messages as a given sender, MAVLink 2 or 1."""

    def __init__(self, system: int = 1, component: int = 1, v1: bool = False) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self.v1 = v1

    def __call__(self, msg) -> bytes:
        buf = msg.pack(self.mav, force_mavlink1=self.v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)


def heartbeat(custom_mode: int = OFFBOARD, armed: bool = True, autopilot: int = mavlink.MAV_AUTOPILOT_PX4,
              mav_type: int = mavlink.MAV_TYPE_QUADROTOR):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base, custom_mode, mavlink.MAV_STATE_ACTIVE, 3)


def imu(time_usec: int, gyro=(0.1, 0.2, 0.3), accel=(0.5, -0.2, -9.81), imu_id: int = 0):
    return mavlink.MAVLink_highres_imu_message(time_usec, *accel, *gyro, 0.2, 0.0, 0.4, 1013.0, 0.0, 100.0, 25.0,
                                               0x1FFF, imu_id)


def attitude(time_boot_ms: int, q=(1.0, 0.0, 0.0, 0.0)):
    return mavlink.MAVLink_attitude_quaternion_message(time_boot_ms, *q, 0.0, 0.0, 0.0, (0, 0, 0, 0))


def fields(m) -> tuple:
    """A measurement as a comparable tuple (numpy arrays as tuples)."""
    return (type(m).__name__,) + tuple(
        tuple(np.asarray(v).ravel().tolist()) if isinstance(v, np.ndarray) else v
        for v in (getattr(m, s) for s in type(m).__slots__))


def stream_of_frames(n_imu: int = 50) -> list[bytes]:
    """A PX4-like sequence: heartbeat, IMU at 400 Hz, attitude every 4th, acks, text."""
    enc = Encoder()
    frames = [enc(heartbeat())]
    for k in range(n_imu):
        frames.append(enc(imu(10_000_000 + 2500 * k, gyro=(0.01 * k, -0.02, 0.03))))
        if k % 4 == 0:
            frames.append(enc(attitude(10_000 + 10 * k // 4, q=(0.9, 0.1, -0.2, 0.3))))
        if k == 20:
            frames.append(enc(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 1, 191)))
            frames.append(enc(mavlink.MAVLink_statustext_message(4, b"Preflight Fail: test", 0, 0)))
    return frames


def wait_for(predicate, timeout: float = 5.0, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- connection strings ----------------------------------------------------------------

@pytest.mark.parametrize("text, kind, address, baud", [
    ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0:14540", 921600),
    ("udp://:14540", "udpin", "0.0.0.0:14540", 921600),
    ("udp://127.0.0.1:14541", "udpin", "127.0.0.1:14541", 921600),
    ("udpout://127.0.0.1:14580", "udpout", "127.0.0.1:14580", 921600),
    ("tcp://10.0.0.2:5760", "tcp", "10.0.0.2:5760", 921600),
    ("tcpout://localhost:5760", "tcp", "localhost:5760", 921600),
    ("serial:///dev/ttyACM0:57600", "serial", "/dev/ttyACM0", 57600),
    ("serial:///dev/ttyACM0", "serial", "/dev/ttyACM0", 921600),
    ("serial:///dev/serial/by-id/usb-PX4_FMU_v5.x_0-if00:921600", "serial",
     "/dev/serial/by-id/usb-PX4_FMU_v5.x_0-if00", 921600),
    ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0:14540", 921600),
    ("udpout:192.168.1.5:14550", "udpout", "192.168.1.5:14550", 921600),
    ("udp:0.0.0.0:14550", "udpin", "0.0.0.0:14550", 921600),
    ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1:5760", 921600),
    ("0.0.0.0:14540", "udpin", "0.0.0.0:14540", 921600),
    ("/dev/ttyACM0", "serial", "/dev/ttyACM0", 921600),
    ("/dev/ttyUSB0,115200", "serial", "/dev/ttyUSB0", 115200),
    ("COM3", "serial", "COM3", 921600),
    ("  udpin://0.0.0.0:14540  ", "udpin", "0.0.0.0:14540", 921600),
])
def test_parse_connection(text, kind, address, baud):
    ep = parse_connection(text, 921600)
    assert (ep.kind, ep.address, ep.baudrate) == (kind, address, baud)
    assert ep.device == (address if kind == "serial" else f"{kind}:{address}")


@pytest.mark.parametrize("text", ["", "udpout://:14580", "udpin://0.0.0.0:port", "udpin://0.0.0.0:70000",
                                  "http://x:1", "udpin://0.0.0.0", "serial://"])
def test_parse_connection_rejects(text):
    with pytest.raises(ValueError):
        parse_connection(text)
    with pytest.raises(ValueError):
        FcLinkConfig(connection=text)


def test_px4_modes():
    assert OFFBOARD == 6 << 16 and LOITER == (4 << 16) | (3 << 24)
    assert px4_mode_name(OFFBOARD) == "OFFBOARD"
    assert px4_mode_name(px4_custom_mode(3)) == "POSCTL"
    assert px4_mode_name(LOITER) == "AUTO.LOITER"
    assert px4_mode_name(LAND) == "AUTO.LAND"
    assert px4_mode_name(px4_custom_mode(4)) == "UNKNOWN(262144)"
    assert px4_mode_name(px4_custom_mode(6, 2)) == f"UNKNOWN({px4_custom_mode(6, 2)})"
    assert all(px4_mode_name(v) == k for k, v in PX4_MODES.items())


# --- decoder ---------------------------------------------------------------------------

@pytest.mark.parametrize("v1", [False, True])
def test_decoder_messages(v1):
    enc = Encoder(v1=v1)
    dec = FcDecoder(FcDecoderConfig(imu_latency_s=0.002))
    q_ned = np.array([0.9, 0.1, -0.2, 0.3]) / np.linalg.norm([0.9, 0.1, -0.2, 0.3])
    data = b"".join([
        enc(heartbeat(OFFBOARD, armed=True)),
        enc(imu(5_000_000)),
        enc(attitude(5_001, q=tuple(q_ned))),
        enc(mavlink.MAVLink_local_position_ned_message(5_002, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3)),
        enc(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 1, 191)),
        enc(mavlink.MAVLink_statustext_message(6, b"Takeoff detected", 0, 0)),
    ])
    out = dec.decode(100.0, data)
    assert [type(m) for m in out] == [FcStatus, ImuSample, AttitudeSample, FcLocalPosition, CommandAck, FcText]
    status, sample, att, pos, ack, text = out
    assert status == FcStatus(100.0, True, "OFFBOARD", OFFBOARD, mavlink.MAV_STATE_ACTIVE)
    np.testing.assert_allclose(sample.gyro, [0.1, -0.2, -0.3], rtol=1e-6)
    np.testing.assert_allclose(sample.accel, [0.5, 0.2, 9.81], rtol=1e-6)
    # One message in one chunk: its own offset is the map, so mapped = arrival - latency.
    assert sample.t == pytest.approx(100.0 - 0.002)
    np.testing.assert_allclose(att.q, quat.normalize(q_ned_frd_to_enu_flu(q_ned)), atol=1e-6)  # w >= 0
    # Stamped 1 ms after the IMU but arrived with it: the smaller offset is the map now.
    assert att.t == pos.t == pytest.approx(100.0)
    np.testing.assert_allclose(pos.p, [2.0, 1.0, 3.0], rtol=1e-6)
    np.testing.assert_allclose(pos.v, [0.2, 0.1, 0.3], rtol=1e-6)
    assert (ack.command, ack.result) == (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert (text.severity, text.text) == (6, "Takeoff detected")
    assert dec.target == (1, 1) and dec.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert dec.counters["frames"] == 6
    assert dec.counters["mavlink1" if v1 else "mavlink2"] == 6
    assert dec.counters["bad_data"] == dec.counters["bad_crc"] == 0
    assert dec.message_counts["HIGHRES_IMU"] == 1


def test_decoder_identity_attitude_is_facing_north():
    """FRD aligned with NED (nose north) is FLU yawed +90° from east in ENU."""
    dec = FcDecoder()
    enc = Encoder()
    out = dec.decode(0.0, enc(heartbeat()) + enc(attitude(1000)))
    np.testing.assert_allclose(out[1].q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-9)


def test_decoder_uses_only_the_target_autopilot():
    fc, other, gcs, companion = Encoder(1, 1), Encoder(2, 1), Encoder(255, 190), Encoder(1, 191)
    dec = FcDecoder()
    out = dec.decode(0.0, b"".join([
        fc(imu(1000)),  # before any heartbeat: no target yet
        gcs(heartbeat(0, False, mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_TYPE_GCS)),
        companion(heartbeat(0, False, mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)),
        fc(heartbeat(LOITER, armed=False)),
        other(heartbeat()), other(imu(2000)),
        companion(heartbeat(0, False, mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)),
        fc(imu(3000, imu_id=1)),
        fc(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190)),  # the GCS's ack
        fc(imu(4000)),
    ]))
    assert dec.target == (1, 1)
    assert [type(m) for m in out] == [FcStatus, ImuSample]
    assert out[0].mode == "AUTO.LOITER" and not out[0].armed
    c = dec.counters
    assert (c["before_target"], c["other_system"], c["other_component"], c["other_imu"], c["ack_other"]) == (
        3, 2, 1, 1, 1)


def test_decoder_configured_target_system():
    dec = FcDecoder(FcDecoderConfig(target_system=2))
    out = dec.decode(0.0, Encoder(1, 1)(heartbeat()) + Encoder(2, 1)(heartbeat(LAND)))
    assert dec.target == (2, 1) and [m.mode for m in out] == ["AUTO.LAND"]


def test_decoder_drops_non_finite_values():
    enc = Encoder()
    dec = FcDecoder()
    out = dec.decode(0.0, enc(heartbeat()) + enc(imu(1000, gyro=(float("nan"), 0, 0)))
                     + enc(attitude(1, q=(0.0, 0.0, 0.0, 0.0))) + enc(imu(2000)))
    assert [type(m) for m in out] == [FcStatus, ImuSample] and dec.counters["invalid_values"] == 2


def _garbage_stream(seed: int) -> tuple[bytes, list[bytes], int]:
    """Valid frames with garbage between many of them: random bytes full of magic bytes,
    truncated frames (a header that claims bytes the next frame owns), corrupted frames,
    fake v2 headers of unknown ids. Returns the stream, the valid frames, the garbage runs."""
    rng = np.random.default_rng(seed)
    frames = stream_of_frames(200)
    parts, runs = [], 0
    for k, f in enumerate(frames):
        if k and rng.random() < 0.5:
            kind = rng.integers(4)
            if kind == 0:
                g = rng.choice([0xFD, 0xFE, 0x00, 0x55, 0xFF], size=rng.integers(1, 40)).astype(np.uint8).tobytes()
            elif kind == 1:
                g = frames[rng.integers(len(frames))][: rng.integers(1, 20)]
            elif kind == 2:
                bad = bytearray(frames[rng.integers(len(frames))])
                bad[-1] ^= 0x5A
                g = bytes(bad)
            else:
                g = bytes([0xFD, rng.integers(0, 256), 0, 0, 7, 1, 1]) + rng.integers(0, 256, 5).astype(np.uint8).tobytes()
            parts.append(g)
            runs += 1
        parts.append(f)
    # A candidate frame waits for the bytes its header claims: garbage near the end can hold
    # the last frames back until more bytes come (live, the next datagram). Pad the end.
    parts.append(bytes(300))
    return b"".join(parts), frames, runs + 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_decoder_recovers_every_frame_from_garbage(seed):
    stream, frames, runs = _garbage_stream(seed)
    clean = FcDecoder()
    expected = [fields(m) for m in clean.decode(1.0, b"".join(frames))]
    dec = FcDecoder()
    got = [fields(m) for m in dec.decode(1.0, stream)]
    assert got == expected
    assert dec.message_counts == clean.message_counts
    c = dec.counters
    assert 0 < c["bad_data"] <= runs and c["bad_crc"] > 0
    # Garbage that happens to look like a frame of an unknown id (its end followed by a
    # magic byte) counts as that, its bytes not as garbage; everything else is garbage.
    garbage = len(stream) - sum(map(len, frames))
    assert garbage - 280 * c["unknown_id"] <= c["bad_bytes"] <= garbage


@pytest.mark.parametrize("seed", [0, 1])
def test_decoder_is_chunking_invariant(seed):
    stream, _, _ = _garbage_stream(seed)
    whole = FcDecoder()
    expected = [fields(m) for m in whole.decode(3.0, stream)]
    rng = np.random.default_rng(seed + 10)
    for sizes in ([1] * len(stream), rng.integers(1, 300, size=len(stream))):
        dec, got, i = FcDecoder(), [], 0
        for size in sizes:
            if i >= len(stream):
                break
            got += [fields(m) for m in dec.decode(3.0, stream[i:i + int(size)])]
            i += int(size)
        assert got == expected
        assert dec.counters == whole.counters and dec.message_counts == whole.message_counts


def test_decoder_replay_is_deterministic():
    """The same (t, chunk) sequence through two decoders gives identical measurements,
    timestamps included (what replay of a recording relies on)."""
    stream, _, _ = _garbage_stream(5)
    rng = np.random.default_rng(7)
    chunks, i, t = [], 0, 50.0
    while i < len(stream):
        n = int(rng.integers(1, 200))
        t += float(rng.exponential(0.002))
        chunks.append((t, stream[i:i + n]))
        i += n

    def run():
        dec = FcDecoder()
        return [fields(m) for t, data in chunks for m in dec.decode(t, data)], dec.counters

    assert run() == run()


# --- clock map -------------------------------------------------------------------------

def test_clock_offset_with_delay_and_jitter():
    rng = np.random.default_rng(0)
    clock, true_offset, delay = FcClock(), 1234.5, 0.003
    errors = []
    for k in range(4000):  # 10 s at 400 Hz
        fc = 20.0 + k / 400.0
        arrival = fc + true_offset + delay + rng.exponential(0.002)
        mapped = clock.update(arrival, fc)
        if k >= 400:
            errors.append(mapped - (fc + true_offset + delay))
    errors = np.abs(errors)
    assert errors.max() < 1e-3 and clock.resets == 0


def test_clock_reboot_and_jumps_reset_the_map():
    clock = FcClock(FcClockConfig(window_s=2.0))
    rng = np.random.default_rng(1)
    t = 0.0
    for k in range(800):
        t = 100.0 + k / 400.0
        clock.update(t + 0.002 + rng.exponential(0.001), 50.0 + k / 400.0)
    # A delay spike does not reset it (delay only ever adds).
    clock.update(t + 0.3, 50.0 + 800 / 400.0)
    assert clock.resets == 0
    # Reboot: FC time starts again near zero; the map follows at once.
    mapped = clock.update(t + 1.0, 0.5)
    assert clock.resets == 1 and mapped == pytest.approx(t + 1.0)
    assert clock.update(t + 1.0025, 0.5025) == pytest.approx(t + 1.0025)
    # A forward jump of the FC clock: counted, the map follows.
    mapped = clock.update(t + 1.005, 100.0)
    assert clock.resets == 2 and mapped == pytest.approx(t + 1.005)
    # ms truncation / stream interleaving within the tolerance is not a reboot.
    clock.update(t + 1.006, 100.0 - 0.001)
    assert clock.resets == 2


def test_decoder_maps_fc_time_and_counts_resets():
    enc = Encoder()
    dec = FcDecoder()
    dec.decode(0.0, enc(heartbeat()))
    ts = []
    for k in range(100):
        ts += [m.t for m in dec.decode(10.0 + k * 0.0025 + 0.001 * (k % 3), enc(imu(2_000_000 + 2500 * k)))]
    np.testing.assert_allclose(np.diff(ts), 0.0025, atol=1e-9)
    dec.decode(11.0, enc(imu(1000)))  # reboot
    assert dec.counters["clock_resets"] == 1


@pytest.mark.skipif(not (REAL / "mavlink").is_dir(), reason="real captures not available")
def test_decoder_on_a_real_tlog():
    """ArduCopter flight log (MAVLink 1, radio noise, 8-byte timestamps between frames that
    the decoder sees as garbage): the per-type counts pymavlink's own tlog reader finds."""
    data = (REAL / "mavlink" / "dronekit_flight_replay_flight.tlog").read_bytes()
    dec = FcDecoder()
    out = []
    for i in range(0, len(data), 4096):
        out += dec.decode(i * 1e-6, data[i:i + 4096])
    mc = dec.message_counts
    for name, n in {"ATTITUDE": 2829, "GPS_RAW_INT": 2858, "RAW_IMU": 2856, "SCALED_IMU2": 2852,
                    "LOCAL_POSITION_NED": 1161, "STATUSTEXT": 25, "COMMAND_LONG": 4, "COMMAND_ACK": 2}.items():
        assert mc[name] == n, name
    assert abs(mc["HEARTBEAT"] - 2421) <= 5
    status = [m for m in out if isinstance(m, FcStatus)]
    assert dec.target == (1, 1) and dec.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert len(status) == 1047 and sum(s.armed for s in status) == 424
    assert sum(isinstance(m, FcLocalPosition) for m in out) == 1161
    assert dec.counters["mavlink1"] > 50_000 and dec.counters["bad_data"] > 0


# --- live link against a fake PX4 ------------------------------------------------------

class FakePx4:
    """A minimal PX4 on loopback UDP: HEARTBEAT at ``heartbeat_hz``, HIGHRES_IMU (50 Hz until
    a SET_MESSAGE_INTERVAL asks otherwise) and ATTITUDE_QUATERNION; answers COMMAND_LONG with
    COMMAND_ACK like PX4 would (OFFBOARD only while setpoints stream), drops the first
    command listed in ``drop_first``; records SET_ATTITUDE_TARGET and our HEARTBEATs."""

    GYRO_FRD = (0.1, 0.2, 0.3)
    ACCEL_FRD = (0.5, -0.2, -9.81)

    def __init__(self, link_port: int, heartbeat_hz: float = 10.0, drop_first=(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,)):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.link_addr = ("127.0.0.1", link_port)
        self.enc = Encoder(1, 1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.heartbeat_hz = heartbeat_hz
        self.imu_interval = 1 / 50
        self.att_interval = 1 / 20
        self.armed = False
        self.custom_mode = px4_custom_mode(3)
        self.boot = time.monotonic()
        self.drop = set(drop_first)
        self.commands: list = []
        self.intervals: list[tuple[int, float]] = []
        self.setpoints: list = []
        self.link_heartbeats: list = []
        self.peer_seen = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._send_loop, daemon=True),
                         threading.Thread(target=self._recv_loop, daemon=True)]

    def start(self):
        for t in self._threads:
            t.start()
        return self

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.sock.close()

    def reboot(self):
        with self._lock:
            self.boot = time.monotonic()
            self.imu_interval, self.att_interval = 1 / 50, 1 / 20

    def _send(self, msg):
        with self._lock:
            buf = self.enc(msg)
        try:
            self.sock.sendto(buf, self.link_addr)
        except OSError:
            pass

    def _send_loop(self):
        now = time.monotonic()
        nxt = {"hb": now, "imu": now, "att": now}
        while not self._stop.is_set():
            now = time.monotonic()
            t_boot = now - self.boot
            if now >= nxt["hb"]:
                nxt["hb"] += 1 / self.heartbeat_hz
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                             self.custom_mode, mavlink.MAV_STATE_ACTIVE, 3))
            if now >= nxt["imu"]:
                nxt["imu"] = max(nxt["imu"] + self.imu_interval, now - 0.01)
                self._send(imu(int(t_boot * 1e6), self.GYRO_FRD, self.ACCEL_FRD))
            if now >= nxt["att"]:
                nxt["att"] = max(nxt["att"] + self.att_interval, now - 0.01)
                self._send(attitude(int(t_boot * 1e3)))
            self._stop.wait(max(0.0, min(nxt.values()) - time.monotonic()))

    def _recv_loop(self):
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.05)[0]:
                continue
            try:
                data, addr = self.sock.recvfrom(65535)
            except OSError:
                return
            self.peer_seen = addr
            for msg in self.parser.parse_buffer(data) or []:
                self._handle(msg)

    def _handle(self, msg):
        name = msg.get_type()
        if name == "HEARTBEAT":
            self.link_heartbeats.append((msg.get_srcSystem(), msg.get_srcComponent(), msg.type, msg.autopilot))
        elif name == "SET_ATTITUDE_TARGET":
            self.setpoints.append((time.monotonic(), msg))
        elif name == "COMMAND_LONG":
            self.commands.append(msg)
            if msg.command in self.drop:
                self.drop.discard(msg.command)
                return
            result = mavlink.MAV_RESULT_ACCEPTED
            if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1.0
            elif msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.intervals.append((int(msg.param1), msg.param2))
                with self._lock:
                    if int(msg.param1) == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
                        self.imu_interval = msg.param2 * 1e-6
                    elif int(msg.param1) == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                        self.att_interval = msg.param2 * 1e-6
            elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                custom = px4_custom_mode(int(msg.param2), int(msg.param3))
                streaming = self.setpoints and time.monotonic() - self.setpoints[-1][0] < 0.5
                if custom == OFFBOARD and not streaming:
                    result = mavlink.MAV_RESULT_DENIED
                else:
                    self.custom_mode = custom
            elif msg.command == mavlink.MAV_CMD_NAV_LAND:
                self.custom_mode = LAND
            self._send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                           msg.get_srcComponent()))


@pytest.fixture
def live():
    port = free_udp_port()
    chunks: list[Chunk] = []
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{port}", heartbeat_hz=10.0, heartbeat_timeout_s=0.5,
                               command_retry_s=0.2, rate_check_s=1.0), chunks.append)
    link.start()
    fake = FakePx4(port).start()
    yield link, fake, chunks
    fake.stop()
    link.stop()


def test_link_against_fake_px4(live):
    link, fake, chunks = live
    assert wait_for(lambda: link.target == (1, 1) and link.connected)
    # Streams requested at the configured rates, and the FC honours them.
    assert wait_for(lambda: {(1e6 / 400, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU), (1e6 / 100, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)}
                    <= {(p2, p1) for p1, p2 in fake.intervals})
    # udpin: our replies reach the FC's address, learned from its datagrams.
    assert wait_for(lambda: fake.link_heartbeats)
    assert fake.link_heartbeats[0] == (1, 191, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    samples = [m for c in chunks for m in c.measurements if isinstance(m, ImuSample)]
    assert samples
    np.testing.assert_allclose(samples[-1].gyro, [0.1, -0.2, -0.3], rtol=1e-6)
    np.testing.assert_allclose(samples[-1].accel, [0.5, 0.2, 9.81], rtol=1e-6)
    assert abs(samples[-1].t - chunks[-1].t) < 0.1

    # Arm: the fake drops the first ARM, the link retries it.
    assert link.arm()
    assert link.wait_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    assert link.counters["command_retries"] >= 1
    # OFFBOARD is refused without a setpoint stream, accepted with one.
    assert link.start_offboard()
    assert link.wait_ack(mavlink.MAV_CMD_DO_SET_MODE, 3.0) == mavlink.MAV_RESULT_DENIED
    for _ in range(10):
        assert link.send_rates(np.array([0.1, 0.2, 0.3]), 0.6)
        time.sleep(0.01)
    assert link.start_offboard()
    assert link.wait_ack(mavlink.MAV_CMD_DO_SET_MODE, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: link.mode == "OFFBOARD" and link.armed)
    assert wait_for(lambda: len(fake.setpoints) >= 10)
    sp = fake.setpoints[-1][1]
    assert (sp.target_system, sp.target_component) == (1, 1)
    assert sp.type_mask == mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    np.testing.assert_allclose([sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate], [0.1, -0.2, -0.3], rtol=1e-6)
    assert sp.thrust == pytest.approx(0.6)
    assert not link.send_rates(np.array([np.nan, 0, 0]), 0.5) and link.counters["setpoints_rejected"] == 1
    assert link.hold() and link.wait_ack(mavlink.MAV_CMD_DO_SET_MODE, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: link.mode == "AUTO.LOITER")
    assert link.land() and link.wait_ack(mavlink.MAV_CMD_NAV_LAND, 3.0) == mavlink.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: link.mode == "AUTO.LAND")
    assert link.disarm(force=True) and link.wait_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3.0) == 0
    assert fake.commands[-1].param2 == 21196.0
    assert wait_for(lambda: not link.armed)

    # An FC reboot (its clock going back) makes the link ask for its streams again.
    n_requests = len(fake.intervals)
    fake.reboot()
    assert wait_for(lambda: len(fake.intervals) >= n_requests + 2)
    assert link.counters["clock_resets"] >= 1

    c = link.counters
    assert c["commands_acked"] >= 6 and c["commands_denied"] == 1 and c["setpoints_sent"] == 10
    assert c["bytes"] == sum(len(ch.data) for ch in chunks) and c["decoder_errors"] == c["sink_errors"] == 0
    assert wait_for(lambda: link.health()["rates_hz"]["imu"] > 100, timeout=3.0)  # 400 requested, 50 before
    health = link.health()
    assert health["state"] == "connected" and health["target"] == [1, 1] and health["mode"] == "AUTO.LAND"

    # The recorded chunks replay to exactly what the link delivered.
    replay = FcLinkConfig().make_decoder()
    live_out = [fields(m) for ch in chunks for m in ch.measurements]
    assert [fields(m) for ch in chunks for m in replay.decode(ch.t, ch.data)][:len(live_out)] == live_out

    # The FC goes silent: link lost after the heartbeat timeout.
    fake.stop()
    assert wait_for(lambda: link.health()["state"] == "lost" and link.counters["link_lost"] == 1, timeout=3.0)
    assert not link.connected
    t0 = time.monotonic()
    link.stop()
    assert time.monotonic() - t0 < 2.0


def test_link_rate_rerequest_and_no_target_sends():
    """Commands before the FC is known are dropped and counted; an FC that does not keep the
    requested rate is asked again."""
    port = free_udp_port()
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{port}", heartbeat_hz=10.0, heartbeat_timeout_s=0.5,
                               rate_check_s=1.0), lambda chunk: None)
    link.start()
    assert not link.arm() and not link.send_rates(np.zeros(3), 0.5)
    assert link.counters["send_dropped"] == 2
    fake = FakePx4(port).start()
    try:
        assert wait_for(lambda: fake.intervals)
        fake.intervals.clear()
        with fake._lock:
            fake.imu_interval = 1 / 50  # the FC falls back to 50 Hz on its own
        assert wait_for(lambda: link.counters["interval_rerequests"] >= 1, timeout=6.0)
        assert wait_for(lambda: fake.intervals)
    finally:
        fake.stop()
        link.stop()


def test_link_udpout_reaches_the_fc():
    """udpout: the link sends first (its heartbeat), the FC answers to the link's ephemeral port."""
    fc_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fc_sock.bind(("127.0.0.1", 0))
    fc_sock.settimeout(3.0)
    chunks: list[Chunk] = []
    link = FcLink(FcLinkConfig(connection=f"udpout://127.0.0.1:{fc_sock.getsockname()[1]}", heartbeat_hz=20.0),
                  chunks.append)
    link.start()
    try:
        data, addr = fc_sock.recvfrom(65535)
        assert FcDecoder(FcDecoderConfig()).decode(0.0, data) == []  # our heartbeat: not an autopilot
        enc = Encoder()
        fc_sock.sendto(enc(heartbeat(LOITER, armed=False)) + enc(imu(1000)), addr)
        assert wait_for(lambda: link.mode == "AUTO.LOITER")
        assert any(isinstance(m, ImuSample) for c in chunks for m in c.measurements)
    finally:
        link.stop()
        fc_sock.close()


def test_link_serial_device_vanishes_and_returns(tmp_path):
    """A serial FC on a pty behind a symlink: the pty goes away (the link counts it and
    backs off), a new one appears under the same name (the link reopens it and decodes)."""
    path = tmp_path / "fc_tty"

    def new_pty():
        master, slave = pty.openpty()
        if path.is_symlink():
            path.unlink()
        path.symlink_to(os.ttyname(slave))
        return master, slave

    master, slave = new_pty()
    chunks: list[Chunk] = []
    link = FcLink(FcLinkConfig(connection=f"serial://{path}:921600", reconnect_min_s=0.05, reconnect_max_s=0.2,
                               heartbeat_hz=20.0), chunks.append)
    link.start()
    enc = Encoder()
    try:
        assert wait_for(lambda: link.counters["opens"] == 1)
        os.write(master, enc(heartbeat(LOITER, armed=False)))
        assert wait_for(lambda: link.mode == "AUTO.LOITER")
        os.close(slave)
        os.close(master)
        path.unlink()
        assert wait_for(lambda: link.counters["reconnects"] == 1 and link.counters["open_failures"] >= 1)
        assert link.health()["state"] == "no_device"
        master, slave = new_pty()
        assert wait_for(lambda: link.counters["opens"] == 2)
        os.write(master, enc(heartbeat(OFFBOARD, armed=True)))
        assert wait_for(lambda: link.mode == "OFFBOARD" and link.armed)
        # Our heartbeats go out over the serial port too.
        assert wait_for(lambda: select.select([master], [], [], 0)[0])
        assert b"\xfd" in os.read(master, 4096)
    finally:
        link.stop()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


def test_link_against_the_virtual_vehicle():
    """The link on the virtual vehicle (sitl.virtual, PX4-like over loopback UDP): streams at
    the requested rate on the FC clock, gravity along +z FLU, level facing east, arming and
    OFFBOARD by PX4's rules (a setpoint stream first)."""
    virtual = pytest.importorskip("sitl.virtual")
    from sitl import SimConfig
    from sitl.virtual_mavlink import MavlinkPortConfig

    port = free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    chunks: list[Chunk] = []
    link = FcLink(FcLinkConfig(connection=f"udpin://127.0.0.1:{port}", heartbeat_timeout_s=1.5), chunks.append)
    vehicle = virtual.VirtualVehicle(SimConfig(), virtual.VirtualVehicleConfig(
        companion=MavlinkPortConfig(local_port=0, remote_port=port),
        gcs=MavlinkPortConfig(local_port=0, remote_port=gcs.getsockname()[1], profile="normal"),
        arm_ready_s=0.2))
    streaming = threading.Event()

    def stream():
        while streaming.is_set():
            link.send_rates(np.zeros(3), 0.2)
            time.sleep(0.02)

    streamer = threading.Thread(target=stream, daemon=True)
    link.start()
    vehicle.start()
    try:
        assert wait_for(lambda: link.connected and link.mode == "AUTO.LOITER" and not link.armed, timeout=10.0)
        n0 = len(chunks)
        assert wait_for(lambda: sum(isinstance(m, ImuSample) for c in chunks[n0:] for m in c.measurements) > 600,
                        timeout=10.0)
        rows = [(c.t, m) for c in chunks[n0:] for m in c.measurements if isinstance(m, ImuSample)][-400:]
        t = np.array([m.t for _, m in rows])
        assert np.median(np.diff(t)) == pytest.approx(1 / 400, rel=0.01)  # 400 Hz on the FC's clock
        # Mapped with TIMESYNC, the lag is the vehicle's true send latency (tens of ms on a
        # loaded machine): never negative, within the envelope map's bound.
        lag = np.array([arrival - m.t for arrival, m in rows])
        assert lag.min() >= 0.0 and lag.max() <= 2.05
        np.testing.assert_allclose(np.mean([m.accel for _, m in rows], axis=0), [0, 0, 9.81], atol=0.1)
        att = [m for c in chunks for m in c.measurements if isinstance(m, AttitudeSample)][-1]
        assert abs(float(att.q @ np.array([1.0, 0, 0, 0]))) == pytest.approx(1.0, abs=1e-3)

        assert link.arm() and link.wait_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3.0) == mavlink.MAV_RESULT_ACCEPTED
        assert link.start_offboard()
        assert link.wait_ack(mavlink.MAV_CMD_DO_SET_MODE, 3.0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        streaming.set()
        streamer.start()
        time.sleep(1.3)  # PX4 wants the stream alive for a second before OFFBOARD
        assert link.start_offboard()
        assert link.wait_ack(mavlink.MAV_CMD_DO_SET_MODE, 3.0) == mavlink.MAV_RESULT_ACCEPTED
        assert wait_for(lambda: link.mode == "OFFBOARD" and link.armed)
        assert link.land() and link.wait_ack(mavlink.MAV_CMD_NAV_LAND, 3.0) == mavlink.MAV_RESULT_ACCEPTED
        assert wait_for(lambda: link.mode == "AUTO.LAND")
        assert link.disarm(force=True)
        assert wait_for(lambda: not link.armed)
        assert vehicle.counters["setpoints"] > 0
        assert link.counters["bad_data"] == 0 and link.counters["decoder_errors"] == 0
    finally:
        streaming.clear()
        vehicle.stop()
        link.stop()
        gcs.close()


def test_delivered_imu_rate_and_the_imu_integ_rate_warning(caplog):
    """PX4 SITL caps HIGHRES_IMU at IMU_INTEG_RATE (248 Hz for 400 asked): the delivered rate
    is the median of five one-second windows after the request, warned about once (naming
    the parameter), not re-requested (within ``tolerance``); a stream at a quarter of the
    request is asked for again after ``check_s``."""
    from links import StreamRates

    caplog.set_level(logging.WARNING, logger="links")
    rates = StreamRates({"imu": 400.0, "attitude": 100.0}, tolerance=0.5, check_s=5.0, warn_ratio=0.9, t0=0.0)
    rates.requested_now(0.0)
    again = []
    for k in range(1, 8 * 248 + 1):
        rates.count("imu")
        if k % 248 == 0:
            for _ in range(100):
                rates.count("attitude")
            again += rates.update(k / 248, connected=True)
    assert rates.imu_delivered_hz == pytest.approx(248.0) and again == []
    warnings = [r.getMessage() for r in caplog.records if "IMU_INTEG_RATE" in r.getMessage()]
    assert len(warnings) == 1 and "248 Hz" in warnings[0]

    slow = StreamRates({"imu": 400.0}, tolerance=0.5, check_s=5.0, warn_ratio=0.9, t0=0.0)
    slow.requested_now(0.0)
    asked = []
    for second in range(1, 8):
        for _ in range(100):
            slow.count("imu")
        asked.append(slow.update(float(second), connected=True))
    assert asked[:4] == [[]] * 4 and ["imu"] in asked[4:]
