"""Bad input for the MAVLink ingestion (``FcDecoder``, ``FcClock``), property-based (issue 6).

Same approach as ``test_fuzz_nmea.py``: generators take a ``random.Random`` and return
bytes; hypothesis draws the structure of each case (which pieces, their seeds, the
chunking), and each property is a case function returning its counts, so
``tools/fuzz_mavlink.py`` runs the same generators and checks at 10⁵ scale.

Valid frames are real messages of every id of the common dialect packed by pymavlink with
random field values (NaN/inf/huge/denormal floats, extreme integers, arbitrary chars,
zero-heavy payloads that MAVLink 2 trims), as MAVLink 1 or 2, signed or not, from random
senders. Garbage: random bytes, floods of magic bytes, truncated and bit-flipped frames,
headers claiming 255-byte payloads, unknown incompatibility flags, frames of unknown ids,
CRC-valid frames of impossible lengths, NMEA text.

Loss condition (``links/fc_decoder.py``): only an accepted frame makes the scan jump, so a
valid frame is lost exactly when garbage and its start form an acceptable frame (known id,
allowed length, matching CRC — and a valid signature when a key is set). The checks below
recover every valid frame, byte for byte and in order, and accept a loss only when such a
frame made of garbage overlaps it (counted as ``hidden``; about one candidate in 2¹⁶ of a
known id with an allowed length passes the CRC by chance). Every byte fed is in exactly one
of ``frame_bytes``, ``bad_bytes`` and ``buffered``; every frame is accepted or counted with
its reason; decoding is the same at any chunking.
"""
from __future__ import annotations

import bisect
import hashlib
import math
import random
import struct
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink
from test_fuzz_nmea import CORRUPTIONS, chunked, corrupt, fast

from estimator.measurements import AttitudeSample, ImuSample
from links import (
    PAYLOAD_LIMITS, FcClock, FcDecoder, FcDecoderConfig, SigningVerifier, advance_signing,
    enable_signing, signing_timestamp,
)

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "mavlink"
TLOG = REAL / "dronekit_flight_replay_flight.tlog"
KEY = hashlib.sha256(b"agile-companion fuzz key").digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()
CONFIG = FcDecoderConfig()
CLOCK = CONFIG.clock
MESSAGE_CLASSES = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)
TARGET = (1, 1)
NOW = signing_timestamp(1.75e9)
"""A signing timestamp of 2025 (10 µs units since 2015)."""
PAD = bytes(300)
"""Appended to every generated stream: a candidate waits for the bytes its header claims
(≤ 280), so without more bytes the last frames could still be held back."""

_FLOATS = (math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45, -1e-45, 1.17e-38, 1.0,
           -1.0, 50.0, -50.0, 490.0, 50.01, 1e6, -9.81)
_INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}


# --- generators: random.Random -> values, messages, bytes ------------------------------

def random_float(rng: random.Random, double: bool = False, zeros: float = 0.2) -> float:
    """Specials (NaN, ±inf, ±0, float32 extremes, denormals, the decoder's limits), zeros,
    or a random sign and magnitude (10⁻¹⁰ .. 10³⁸, 10³⁰⁰ for doubles)."""
    r = rng.random()
    if r < zeros:
        return 0.0
    if r < zeros + 0.3:
        return rng.choice(_FLOATS)
    return rng.uniform(-1.0, 1.0) * 10.0 ** rng.uniform(-10.0, 300.0 if double else 38.0)


def random_value(rng: random.Random, ftype: str, count: int, zeros: float):
    """A value for a field of C type ``ftype`` (``count`` > 0: an array of that many)."""
    if ftype == "char":
        if not count:
            return bytes([rng.randrange(256)])
        n = 0 if rng.random() < zeros else rng.randint(0, count)
        return bytes(rng.choices(range(256), k=n)) if rng.random() < 0.5 else bytes(
            rng.choices(b"ABCabc012 _.:-\n", k=n))
    if count:
        return [random_value(rng, ftype, 0, zeros) for _ in range(count)]
    if ftype in ("float", "double"):
        return random_float(rng, ftype == "double", zeros)
    lo, hi = _INT_RANGES[ftype]
    if rng.random() < zeros:
        return 0
    return rng.choice((lo, hi, rng.randint(lo, hi), rng.randint(0, min(hi, 255))))


def random_message(rng: random.Random, cls: type | None = None) -> mavlink.MAVLink_message:
    """A message of ``cls`` (else of any id of the common dialect) with random fields;
    one in four is mostly zeros, so MAVLink 2 trims much of its payload."""
    cls = cls or rng.choice(MESSAGE_CLASSES)
    counts = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    zeros = 0.9 if rng.random() < 0.25 else 0.2
    return cls(*(random_value(rng, t, counts[n], zeros) for n, t in zip(cls.fieldnames, cls.fieldtypes)))


class Sender:
    """Packs messages as one MAVLink sender (its own sequence numbers), optionally signing
    MAVLink 2 frames with ``key`` as link ``link_id`` starting at ``timestamp``."""

    def __init__(self, system: int, component: int, key: bytes | None = None, link_id: int = 0,
                 timestamp: int = NOW) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        if key is not None:
            enable_signing(self.mav, key, link_id)
            advance_signing(self.mav, timestamp)

    def __call__(self, msg, v1: bool = False) -> bytes:
        data = msg.pack(self.mav, force_mavlink1=v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(data)


def message_frame(rng: random.Random) -> bytes:
    """A random message from a random sender: MAVLink 1 (ids < 256) or 2, a third signed."""
    msg = random_message(rng)
    key = rng.choice((None, None, KEY, WRONG_KEY))
    sender = Sender(rng.randint(0, 255), rng.randint(0, 255), key, rng.randint(0, 255),
                    rng.randint(0, 2**48 - 2**20))
    sender.mav.seq = rng.randrange(256)
    return sender(msg, v1=type(msg).id < 256 and rng.random() < 0.35)  # (msg.id may be a field)


def target_frame(rng: random.Random) -> bytes:
    """A message the decoder acts on, from the autopilot (1, 1): HEARTBEAT, HIGHRES_IMU,
    ATTITUDE_QUATERNION, LOCAL_POSITION_NED, COMMAND_ACK or STATUSTEXT with random fields."""
    cls = rng.choice((mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_highres_imu_message,
                      mavlink.MAVLink_attitude_quaternion_message, mavlink.MAVLink_local_position_ned_message,
                      mavlink.MAVLink_command_ack_message, mavlink.MAVLink_statustext_message))
    msg = random_message(rng, cls)
    if cls is mavlink.MAVLink_heartbeat_message and rng.random() < 0.7:
        msg.autopilot, msg.type = mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR
    if cls is mavlink.MAVLink_highres_imu_message and rng.random() < 0.7:
        msg.id = 0
    return Sender(*TARGET)(msg, v1=rng.random() < 0.3)


def _crc(header_and_payload: bytes, msg_id: int) -> bytes:
    crc = mavlink.x25crc(header_and_payload[1:])
    crc.accumulate(struct.pack("B", mavlink.mavlink_map[msg_id].crc_extra))
    return struct.pack("<H", crc.crc)


def raw_frame(msg_id: int, payload: bytes, v1: bool, system: int = 1, component: int = 1, seq: int = 0) -> bytes:
    """A frame of ``msg_id`` with exactly ``payload`` and a correct CRC, whatever its length."""
    if v1:
        header = struct.pack("<BBBBBB", 0xFE, len(payload), seq, system, component, msg_id)
    else:
        header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, system, component, msg_id & 0xFFFF,
                             msg_id >> 16)
    return header + payload + _crc(header + payload, msg_id)


def wrong_length_frame(rng: random.Random) -> bytes:
    """A CRC-valid frame of a known id whose payload length that id does not allow:
    MAVLink 2 empty or longer than all fields with extensions; MAVLink 1 shorter than the
    base fields or longer than all."""
    cls = rng.choice(MESSAGE_CLASSES)
    base, full = PAYLOAD_LIMITS[cls.id]
    v1 = cls.id < 256 and rng.random() < 0.5
    if v1 and base > 0 and rng.random() < 0.5:
        n = rng.randrange(base)
    elif not v1 and rng.random() < 0.3:
        n = 0
    elif full < 255:
        n = rng.randint(full + 1, 255)
    else:
        return b""
    return raw_frame(cls.id, rng.randbytes(n), v1, rng.randrange(256), rng.randrange(256))


def unknown_id_frame(rng: random.Random) -> bytes:
    """A MAVLink 2 frame of an id the common dialect does not define (its CRC cannot be checked)."""
    msg_id = rng.randrange(1 << 24)
    while msg_id in mavlink.mavlink_map:
        msg_id = rng.randrange(1 << 24)
    n = rng.randrange(256)
    return struct.pack("<BBBBBBBHB", 0xFD, n, 0, 0, 0, 1, 1, msg_id & 0xFFFF, msg_id >> 16) + rng.randbytes(n + 2)


def flipped_frame(rng: random.Random) -> bytes:
    """A valid frame with 1-3 bits flipped in what its CRC covers (a flip in a signature
    leaves a CRC-valid frame: that is a valid frame for a decoder without the key)."""
    data = bytearray(message_frame(rng))
    covered = len(data) - (13 if data[0] == 0xFD and data[2] & 1 else 0)
    for bit in rng.sample(range(8 * covered), rng.randint(1, 3)):  # distinct bits: two flips must not cancel
        data[bit // 8] ^= 1 << bit % 8
    return bytes(data)


GARBAGE = {
    "random_bytes": lambda rng: rng.randbytes(rng.randint(1, 300)),
    "magic_flood": lambda rng: bytes(rng.choices((0xFD, 0xFE, 0xFD, 0xFE, 0x00, 0xFF, 0x01, 0x09),
                                                 k=rng.randint(1, 120))),
    "truncated_frame": lambda rng: (lambda f: f[: rng.randrange(1, len(f))])(message_frame(rng)),
    "flipped_frame": flipped_frame,
    "long_header": lambda rng: bytes([rng.choice((0xFD, 0xFE)), 0xFF, 0, 0]) + rng.randbytes(rng.randint(0, 40)),
    "bad_flags": lambda rng: bytes([0xFD, rng.randrange(256), rng.randrange(2, 256)]) + rng.randbytes(
        rng.randint(0, 20)),
    "unknown_id": unknown_id_frame,
    "wrong_length": wrong_length_frame,
    "nmea": lambda rng: b"$GNGGA,123519.00,4807.038,N,01131.000,E,4,08,0.9,545.4,M,46.9,M,,*4F\r\n",
    "zeros": lambda rng: bytes(rng.randint(1, 64)),
}
VALID = {"message": message_frame, "target": target_frame}
KINDS = ("message",) * 4 + ("target",) * 4 + tuple(GARBAGE)


def piece(kind: str, seed: int) -> bytes:
    rng = random.Random(f"{kind}:{seed}")
    return (VALID.get(kind) or GARBAGE[kind])(rng)


# --- checks ------------------------------------------------------------------------------

class RecordingDecoder(FcDecoder):
    """An ``FcDecoder`` that also keeps the bytes of every frame it accepts (test instrument)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.accepted: list[bytes] = []

    def _handle(self, t, msg, out) -> None:
        self.accepted.append(bytes(msg.get_msgbuf()))
        super()._handle(t, msg, out)


def fields(m) -> tuple:
    return (type(m).__name__,) + tuple(
        tuple(np.asarray(v).ravel().tolist()) if isinstance(v, np.ndarray) else v
        for v in (getattr(m, s) for s in type(m).__slots__))


def check_accounting(dec: FcDecoder) -> None:
    """Every byte fed is in exactly one of frame_bytes, bad_bytes, buffered; every frame is
    accepted (``message_counts``) or counted with the reason it was not."""
    c = dec.counters
    assert c["bytes"] == c["frame_bytes"] + c["bad_bytes"] + dec.buffered
    assert c["frames"] == sum(dec.message_counts.values()) + c["unknown_id"] + sum(
        c[r] for r in SigningVerifier.REASONS)
    assert c["frames"] == c["mavlink1"] + c["mavlink2"] and c["signed"] <= c["mavlink2"]
    assert 0 <= dec.buffered <= 280


def check_measurements(out: list, arrival: float) -> None:
    """What reaches the estimator is finite, within the limits, unit-norm, and stamped no
    later than its arrival and no earlier than the clock map's bound before it."""
    for m in out:
        if isinstance(m, (ImuSample, AttitudeSample)):
            assert arrival - CLOCK.window_s - CLOCK.backward_tolerance_s - 0.02 <= m.t <= arrival
        if isinstance(m, ImuSample):
            assert np.all(np.abs(m.gyro) <= CONFIG.max_gyro_radps) and np.all(np.abs(m.accel) <= CONFIG.max_accel_mps2)
        elif isinstance(m, AttitudeSample):
            assert np.all(np.isfinite(m.q)) and abs(np.linalg.norm(m.q) - 1.0) < 1e-9


def decode_checked(stream: bytes, chunk_seed: int, max_chunk: int, key: bytes | None = None,
                   times=None) -> RecordingDecoder:
    """``stream`` through a decoder whole and through another cut at random: the same
    measurements, counters and accepted frames; accounting and measurement checks on the
    cut one (arrival times: ``times``, a per-chunk iterator, else 10 ms steps)."""
    whole = RecordingDecoder(signing_key=key)
    expected = [fields(m) for m in whole.decode(1.0, stream)]
    dec = RecordingDecoder(signing_key=key)
    got, t = [], 1.0
    for chunk in chunked(stream, random.Random(chunk_seed), max_chunk):
        t = next(times) if times is not None else t + 0.01
        out = dec.decode(t, chunk)
        check_measurements(out, t)
        got += [fields(m)[:1] + fields(m)[2:] for m in out]  # without t: it depends on the arrivals
        check_accounting(dec)
    assert got == [f[:1] + f[2:] for f in expected]
    assert dec.counters | {"clock_resets": 0} == whole.counters | {"clock_resets": 0}
    assert dec.accepted == whole.accepted and dec.message_counts == whole.message_counts
    return dec


def frame_offsets(stream: bytes, frames: list[bytes]) -> list[int]:
    """Where each of ``frames`` (accepted, so in order, each starting after the checked
    part of the one before: a signed frame's signature may overlap the next) is in ``stream``."""
    out, pos = [], 0
    for f in frames:
        pos = stream.index(f, pos)
        out.append(pos)
        pos += len(f) - (13 if f[0] == 0xFD and f[2] & 1 else 0)
    return out


def check_recovery(stream: bytes, originals: list[tuple[int, bytes]], accepted: list[bytes]) -> Counter:
    """Every original (offset, frame) is among the accepted frames, unless an accepted
    frame that is none of them (made of garbage) overlaps it: the stated loss condition."""
    got = set(zip(frame_offsets(stream, accepted), accepted))
    wanted = set(originals)
    intruders = [(o, f) for o, f in got if (o, f) not in wanted]
    hidden = 0
    for o, f in wanted - got:
        assert any(io < o + len(f) and o < io + len(i) for io, i in intruders), f"frame at {o} lost"
        hidden += 1
    unverified = 0
    for _, f in intruders:
        msg = mavlink.MAVLink(None).decode(bytearray(f))  # made of garbage, but a real frame
        assert msg.get_msgId() in PAYLOAD_LIMITS
        # A signed frame cut in its signature, completed by whatever followed: its header,
        # payload and CRC are genuine; only a key could tell.
        unverified += f[0] == 0xFD and f[2] & 1
    return Counter(expected=len(wanted), recovered=len(wanted & got), hidden=hidden,
                   unverified_signatures=unverified, crc_collisions=len(intruders) - unverified)


def decoder_stats(dec: FcDecoder) -> Counter:
    c = dec.counters
    keys = ("bytes", "frames", "frame_bytes", "bad_bytes", "bad_length", "bad_crc", "unknown_id",
            *SigningVerifier.REASONS, "invalid_values", "clock_resets")
    return Counter({k: c[k] for k in keys}) + Counter(buffered=dec.buffered)


# --- the cases (tools/fuzz_mavlink.py runs them at scale) ------------------------------

def stream_case(pieces: list[tuple[str, int]], chunk_seed: int, max_chunk: int) -> Counter:
    """Valid frames and garbage in any order, at any chunking: every valid frame recovered
    (or hidden by the loss condition), all accounted, all measurements sane."""
    parts = [(kind, piece(kind, seed)) for kind, seed in pieces]
    stream, originals, pos = b"", [], 0
    for kind, data in parts:
        if kind in VALID:
            originals.append((pos, data))
        stream += data
        pos += len(data)
    stream += PAD
    dec = decode_checked(stream, chunk_seed, max_chunk)
    return decoder_stats(dec) + check_recovery(stream, originals, dec.accepted)


def random_bytes_case(data: bytes, chunk_seed: int, max_chunk: int) -> Counter:
    """Arbitrary bytes: nothing raised, the same at any chunking, all accounted."""
    dec = decode_checked(data, chunk_seed, max_chunk)
    return decoder_stats(dec) + Counter(accepted=len(dec.accepted))


SAMPLE_KINDS = ("imu", "imu", "imu", "attitude", "heartbeat")
TIME_MOVES = ("step", "step", "step", "step", "jitter", "back_small", "back_large", "forward_large", "zero",
              "max", "stuck", "huge_random")


def _time_move(rng: random.Random, kind: str, now_us: int) -> int:
    return {"step": now_us + 2500, "jitter": now_us + rng.randint(-3000, 8000), "stuck": now_us,
            "back_small": now_us - rng.randint(0, 50_000), "back_large": now_us - rng.randint(10**6, 10**12),
            "forward_large": now_us + rng.randint(10**6, 10**15), "zero": 0, "max": 2**64 - 1,
            "huge_random": rng.randrange(2**64)}[kind]


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def values_case(seed: int, n: int, chunk_seed: int, max_chunk: int) -> Counter:
    """The autopilot's IMU and attitude with random values (NaN, inf, beyond the limits,
    non-unit quaternions) and random time moves (jumps either way, 0, 2⁶⁴−1, stuck):
    exactly the impossible ones are counted and dropped, the others all come out, each
    stamped within the clock map's bounds of its arrival; big jumps reset the map."""
    rng = random.Random(seed)
    enc = Sender(*TARGET)
    frames = [enc(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))]
    invalid = valid = 0
    now_us = rng.randrange(2**40)
    for _ in range(n):
        kind = rng.choice(SAMPLE_KINDS)
        now_us = max(0, min(2**64 - 1, _time_move(rng, rng.choice(TIME_MOVES), now_us)))
        if kind == "imu":
            scale = rng.choice((1.0, 10.0, 60.0, 600.0))
            gyro = [random_float(rng, zeros=0.1) if rng.random() < 0.1 else rng.gauss(0, 1) * scale for _ in range(3)]
            accel = [random_float(rng, zeros=0.1) if rng.random() < 0.1 else rng.gauss(0, 10) * scale
                     for _ in range(3)]
            msg = mavlink.MAVLink_highres_imu_message(now_us, *accel, *gyro, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            ok = all(abs(_f32(v)) <= CONFIG.max_gyro_radps for v in gyro) and all(
                abs(_f32(v)) <= CONFIG.max_accel_mps2 for v in accel)
        elif kind == "attitude":
            q = np.array([rng.gauss(0, 1) for _ in range(4)])
            q = q / np.linalg.norm(q) * rng.choice((1.0, 1.0, 1.0 + rng.uniform(-0.02, 0.02), 0.0, 2.0))
            if rng.random() < 0.1:
                q[rng.randrange(4)] = rng.choice((math.nan, math.inf, -math.inf))
            q = [_f32(float(v)) for v in q]
            msg = mavlink.MAVLink_attitude_quaternion_message(now_us // 1000 % 2**32, *q, 0, 0, 0)
            norm = math.sqrt(sum(v * v for v in q)) if all(map(math.isfinite, q)) else math.nan
            ok = abs(norm - 1.0) <= CONFIG.quaternion_norm_tolerance
        else:
            msg = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
            ok = None
        if ok is not None:
            valid += ok
            invalid += not ok
        frames.append(enc(msg, v1=rng.random() < 0.2))
    arrivals = iter(np.cumsum(np.random.default_rng(seed).exponential(0.003, size=1 << 16)) + 10.0)
    stream = b"".join(frames)
    dec = decode_checked(stream, chunk_seed, max_chunk, times=arrivals)
    assert dec.counters["invalid_values"] == invalid
    samples = sum(dec.message_counts.get(k, 0) for k in ("HIGHRES_IMU", "ATTITUDE_QUATERNION")) - invalid
    assert samples == valid
    return decoder_stats(dec) + Counter(expected=len(frames), recovered=len(dec.accepted), samples_expected=valid,
                                        samples_emitted=samples)


def clock_case(fc_times: list[float], gaps: list[float]) -> Counter:
    """FcClock over any FC times: never later than the arrival, never earlier than
    window + tolerance before it; a reset maps the sample to its arrival."""
    clock, arrival, resets = FcClock(CLOCK), 100.0, 0
    for fc, gap in zip(fc_times, gaps):
        arrival += gap
        mapped = clock.update(arrival, fc)
        assert arrival - CLOCK.window_s - CLOCK.backward_tolerance_s - 1e-15 * abs(fc) - 1e-9 <= mapped <= arrival
        if clock.resets != resets:
            assert abs(mapped - arrival) <= 1e-15 * abs(fc) + 1e-9
            resets = clock.resets
    return Counter(clock_samples=len(fc_times), clock_map_resets=clock.resets)


SIGNING_KINDS = ("good",) * 6 + ("wrong_key", "unsigned", "unsigned_v1", "replay", "jump_ahead", "restart_behind",
                                 "new_stream_old", "forged_future", "garbage")


def signing_case(pieces: list[tuple[str, int]], chunk_seed: int, max_chunk: int) -> Counter:
    """A decoder with the key: exactly the frames the signing rules accept come out —
    correctly signed, timestamp newer than its stream's last (a new stream at most a
    minute behind the newest accepted) — whatever unsigned, wrongly signed, replayed or
    forged frames and garbage surround them; each refusal counted with its reason."""
    streams = [Sender(1, 1, KEY, 0), Sender(1, 1, KEY, 1), Sender(1, 200, KEY, 0), Sender(7, 1, KEY, 3)]
    wrong, plain = Sender(1, 1, WRONG_KEY, 0), Sender(1, 1)
    sent: list[bytes] = []
    parts: list[tuple[str, bytes]] = []
    for kind, seed in pieces:
        rng = random.Random(f"{kind}:{seed}")
        msg = random_message(rng, rng.choice((mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_highres_imu_message,
                                              mavlink.MAVLink_command_ack_message)))
        s = rng.choice(streams)
        if kind in ("good", "jump_ahead", "restart_behind"):
            if kind == "jump_ahead":
                advance_signing(s.mav, s.mav.signing.timestamp + rng.randint(1, 10**9))
            elif kind == "restart_behind":
                s.mav.signing.timestamp -= rng.randint(0, 10**7)
            data = s(msg)
            sent.append(data)
        elif kind == "wrong_key":
            data = wrong(msg)
        elif kind == "unsigned":
            data = plain(msg)
        elif kind == "unsigned_v1":
            data = plain(msg, v1=True)
        elif kind == "replay":
            data = rng.choice(sent) if sent else plain(msg)
        elif kind == "new_stream_old":
            data = Sender(rng.randint(1, 255), 1, KEY, rng.randint(4, 255), NOW - rng.randint(0, 10**8))(msg)
        elif kind == "forged_future":
            data = Sender(1, 1, WRONG_KEY, 0, 2**48 - 2**20)(msg)
        else:
            data = piece(rng.choice(tuple(GARBAGE)), seed)
        parts.append((kind, data))
    stream = b"".join(d for _, d in parts) + PAD
    # The rules, applied to the frames in stream order (the oracle).
    last: dict[tuple, int] = {}
    local, expected, pos = 0, [], 0
    reasons = Counter()
    for kind, data in parts:
        if kind != "garbage":
            reason = _signing_reason(data, last, local)
            if reason is None:
                ts = int.from_bytes(data[-12:-6], "little")
                last[(data[-13], data[5], data[6])] = ts
                local = max(local, ts)
                expected.append((pos, data))
            else:
                reasons[reason] += 1
        pos += len(data)
    dec = decode_checked(stream, chunk_seed, max_chunk, key=KEY)
    stats = check_recovery(stream, expected, dec.accepted)
    assert stats["hidden"] == stats["crc_collisions"] == stats["unverified_signatures"] == 0  # verified

    for reason, n in reasons.items():
        assert dec.counters[reason] >= n  # more: garbage that frames as an unsigned frame
    return decoder_stats(dec) + stats


def _signing_reason(frame: bytes, last: dict, local: int) -> str | None:
    if frame[0] != 0xFD or not frame[2] & 1:
        return "unsigned"
    if hashlib.sha256(KEY + frame[:-6]).digest()[:6] != frame[-6:]:
        return "bad_signature"
    ts, stream = int.from_bytes(frame[-12:-6], "little"), (frame[-13], frame[5], frame[6])
    if stream in last:
        return None if ts > last[stream] else "replayed"
    return None if ts + 6_000_000 >= local else "replayed"


# --- real capture ------------------------------------------------------------------------

_CAPTURE: dict = {}


def tlog_frames() -> tuple[bytes, list[tuple[int, int]], list[bytes]]:
    """The real tlog, the (start, end) of every frame a clean decode accepts, and those frames."""
    if "data" not in _CAPTURE:
        if not TLOG.exists():
            pytest.skip(f"real capture {TLOG} not available")
        data = TLOG.read_bytes()
        dec = RecordingDecoder()
        dec.decode(0.0, data + PAD)
        offsets = frame_offsets(data, dec.accepted)
        spans = [(o, o + len(f)) for o, f in zip(offsets, dec.accepted)]
        _CAPTURE.update(data=data, spans=spans, ends=[b for _, b in spans], frames=dec.accepted)
    return _CAPTURE["data"], _CAPTURE["spans"], _CAPTURE["frames"]


def tlog_case(seed: int, mode: str, n: int, window: int) -> Counter:
    """A window of the real tlog (ArduCopter, MAVLink 1, 8-byte timestamps between frames)
    with ``n`` corruptions of ``mode``: every frame none landed in is recovered unless a
    frame made by the corruption (a CRC collision across a seam, not in the clean capture)
    overlaps it — the loss condition, counted as ``hidden`` — so at least (frames − touched
    − hidden) come out, and every frame that comes out is an original one or such a stray."""
    data, spans, frames = tlog_frames()
    rng = random.Random(seed)
    w0 = rng.randrange(max(1, len(data) - window))
    # Frames do not overlap: starts and ends are both sorted.
    inside = range(bisect.bisect_left(spans, (w0, 0)), bisect.bisect_right(_CAPTURE["ends"], w0 + window))
    if not inside:
        return Counter(cases_without_frames=1)
    # The window ends in the timestamp after its last frame, not inside a frame: what
    # follows a cut frame (the padding, an insertion) could complete it.
    part = data[w0:spans[inside[-1]][1] + rng.randrange(8)]
    local = [(spans[k][0] - w0, spans[k][1] - w0) for k in inside]
    originals = [frames[k] for k in inside]
    corrupted, touched = corrupt(part, local, rng, mode, n)
    dec = RecordingDecoder()
    dec.decode(0.0, corrupted + PAD)
    check_accounting(dec)
    recovered = Counter(dec.accepted)
    untouched = Counter(originals[k] for k in range(len(local)) if k not in touched)
    original_set = set(originals)
    strays = [(o, f) for o, f in zip(frame_offsets(corrupted, dec.accepted), dec.accepted) if f not in original_set]
    assert all(f not in data for _, f in strays)  # made by the corruption (a CRC collision)
    lost = untouched - recovered
    for f in lost:  # only as the loss condition says: a stray overlaps it
        at = [i for i in range(len(corrupted)) if corrupted.startswith(f, i)]
        assert any(o < p + len(f) and p < o + len(g) for p in at for o, g in strays)
    assert sum(recovered[f] for f in original_set) + sum(lost.values()) >= len(local) - len(touched)
    return decoder_stats(dec) + Counter(expected=sum(untouched.values()), recovered=sum((untouched & recovered).values()),
                                        hidden=sum(lost.values()), strays=len(strays), touched=len(touched))


# --- properties --------------------------------------------------------------------------

PIECES = st.lists(st.tuples(st.sampled_from(KINDS), st.integers(0, 2**32 - 1)), max_size=30)
CHUNKS = st.sampled_from((1, 3, 17, 100, 1500))


@fast(300)
@given(pieces=PIECES, chunk_seed=st.integers(0, 2**32 - 1), max_chunk=CHUNKS)
def test_every_valid_frame_is_recovered_whatever_surrounds_it(pieces, chunk_seed, max_chunk):
    stream_case(pieces, chunk_seed, max_chunk)


@fast(200)
@given(data=st.binary(max_size=3000), chunk_seed=st.integers(0, 2**32 - 1), max_chunk=CHUNKS)
def test_any_bytes_at_any_chunking(data, chunk_seed, max_chunk):
    random_bytes_case(data, chunk_seed, max_chunk)


@fast(150)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 120), chunk_seed=st.integers(0, 2**32 - 1),
       max_chunk=CHUNKS)
def test_impossible_values_never_reach_the_estimator(seed, n, chunk_seed, max_chunk):
    values_case(seed, n, chunk_seed, max_chunk)


FC_TIMES = st.one_of(st.floats(0.0, 2**64 * 1e-6), st.sampled_from((0.0, (2**64 - 1) * 1e-6, 1e-6, 4294967.295)),
                     st.floats(100.0, 100.5))


@fast(100)
@given(fc_times=st.lists(FC_TIMES, min_size=1, max_size=200),
       gaps=st.lists(st.one_of(st.just(0.0025), st.floats(0.0, 5.0)), min_size=200, max_size=200))
def test_clock_map_stays_within_its_bounds(fc_times, gaps):
    clock_case(fc_times, gaps)


@fast(200)
@given(pieces=st.lists(st.tuples(st.sampled_from(SIGNING_KINDS), st.integers(0, 2**32 - 1)), max_size=40),
       chunk_seed=st.integers(0, 2**32 - 1), max_chunk=CHUNKS)
def test_with_a_key_exactly_the_correctly_signed_frames_come_out(pieces, chunk_seed, max_chunk):
    signing_case(pieces, chunk_seed, max_chunk)


@fast(20)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(CORRUPTIONS + ("mixed",)), n=st.integers(1, 40),
       window=st.sampled_from((2000, 20000, 200000)))
def test_corrupted_tlog_loses_only_the_frames_touched(seed, mode, n, window):
    tlog_case(seed, mode, n, window)


def test_whole_corrupted_tlog():
    """The whole capture, 2000 mixed corruptions."""
    data, spans, _ = tlog_frames()
    stats = tlog_case(1, "mixed", 2000, len(data))
    assert stats["recovered"] + stats["hidden"] == stats["expected"] > 50_000


# --- the rules, one at a time -------------------------------------------------------------

def test_trimmed_payloads_decode_as_sent():
    """MAVLink 2 drops trailing zero bytes (not the first): an all-zero HEARTBEAT travels
    with a 1-byte payload, an ATTITUDE_QUATERNION without its zero extensions."""
    enc = Sender(*TARGET)
    hb = enc(mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0))
    att = enc(mavlink.MAVLink_attitude_quaternion_message(5, 1.0, 0, 0, 0, 0, 0, 0, (0, 0, 0, 0)))
    assert hb[1] == 1 and att[1] < PAYLOAD_LIMITS[mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION][0]
    dec = RecordingDecoder()
    dec.decode(0.0, hb + att)
    assert dec.accepted == [hb, att] and dec.counters["bad_length"] == 0


def test_mavlink1_with_and_without_extensions():
    """The C library sends MAVLink 1 with the base fields only, pymavlink with extensions too."""
    base = raw_frame(mavlink.MAVLINK_MSG_ID_COMMAND_ACK, struct.pack("<HB", 400, 0), v1=True)
    full = Sender(*TARGET)(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 1, 191), v1=True)
    assert len(base) == 6 + 3 + 2 and len(full) == 6 + 10 + 2
    dec = RecordingDecoder()
    dec.decode(0.0, base + full)
    assert dec.accepted == [base, full]


@pytest.mark.parametrize("payload_len, v1", [(0, False), (64, False), (255, False), (2, True), (11, True)])
def test_impossible_lengths_are_refused_and_hide_nothing(payload_len, v1):
    """CRC-valid COMMAND_ACKs (base 3, full 10 bytes) of lengths the id cannot have, each
    claiming bytes a valid frame behind it owns: refused, the frame behind recovered."""
    bad = raw_frame(mavlink.MAVLINK_MSG_ID_COMMAND_ACK, bytes(range(1, payload_len + 1)), v1)
    good = Sender(*TARGET)(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    dec = RecordingDecoder()
    dec.decode(0.0, bad + good + PAD)
    assert dec.accepted == [good] and dec.counters["bad_length"] == 1
    check_accounting(dec)


def test_limits_of_the_values():
    enc = Sender(*TARGET)
    dec = FcDecoder()
    dec.decode(0.0, enc(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)))

    def imu(gyro, accel=(0.0, 0.0, -9.81)):
        return dec.decode(1.0, enc(mavlink.MAVLink_highres_imu_message(10**6, *accel, *gyro, 0, 0, 0, 0, 0, 0, 0,
                                                                       0, 0)))

    def att(q):
        return dec.decode(1.0, enc(mavlink.MAVLink_attitude_quaternion_message(1000, *q, 0, 0, 0)))

    assert len(imu((50.0, -50.0, 0.0))) == 1 and len(imu((0.0, 0.0, 0.0), (490.0, -490.0, 0.0))) == 1
    assert imu((50.01, 0.0, 0.0)) == imu((0.0, 0.0, 0.0), (0.0, 490.1, 0.0)) == imu((0.0, -math.inf, 0.0)) == []
    assert len(att((0.995, 0.0, 0.0, 0.0))) == 1 and att((0.98, 0.0, 0.0, 0.0)) == att((1.0, 0.0, math.nan, 0)) == []
    assert dec.counters["invalid_values"] == 5


def test_a_forged_future_timestamp_does_not_lock_the_stream_out():
    """pymavlink's check_signature stores the timestamp before checking the signature: one
    forged frame far in the future makes it refuse the genuine stream from then on."""
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    forged = Sender(1, 1, WRONG_KEY, 0, 2**48 - 10)(hb)
    genuine = Sender(1, 1, KEY, 0, NOW)(hb)
    dec = RecordingDecoder(signing_key=KEY)
    dec.decode(0.0, forged + genuine)
    assert dec.accepted == [genuine] and dec.counters["bad_signature"] == 1
    theirs = mavlink.MAVLink(None)
    theirs.signing.secret_key = KEY
    with pytest.raises(mavlink.MAVError):
        theirs.decode(bytearray(forged))
    with pytest.raises(mavlink.MAVError):  # the genuine frame, refused after the forgery
        theirs.decode(bytearray(genuine))


def test_signing_rules():
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    fc = Sender(1, 1, KEY, 0, NOW)
    first, second = fc(hb), fc(hb)
    old_stream = Sender(1, 1, KEY, 9, NOW - 6_000_001)(hb)
    recent_stream = Sender(1, 1, KEY, 8, NOW - 5_999_990)(hb)
    dec = RecordingDecoder(signing_key=KEY)
    dec.decode(0.0, first + first + second + old_stream + recent_stream + Sender(1, 1)(hb) + Sender(1, 1)(hb, True))
    assert dec.accepted == [first, second, recent_stream]
    c = dec.counters
    assert (c["replayed"], c["unsigned"], c["signed"]) == (2, 2, 5)
    assert dec.signing and dec.signing_timestamp == NOW + 1
    assert "streams" in repr(dec._verifier) and KEY.hex() not in repr(dec._verifier)


def test_stream_table_is_bounded():
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    verifier = SigningVerifier(KEY, max_streams=3)
    results = [verifier.check(Sender(1, 1, KEY, link, NOW)(hb)) for link in range(5)]
    assert results == [None, None, None, "too_many_streams", "too_many_streams"]


@pytest.mark.parametrize("kind", ["magic_flood", "long_header", "random_bytes", "candidates"])
def test_decoder_work_is_bounded(kind):
    """No hang: 200 kB of the worst garbage goes through well above a 921600 Bd serial
    line's 92 kB/s (measured: 3.3 MB/s random bytes, 0.5-0.8 MB/s magic floods and long headers,
    0.35 MB/s for back-to-back candidates of known ids and allowed lengths, each failing
    its CRC — the most work a byte can cost)."""
    rng = random.Random(kind)
    data = b""
    while len(data) < 200_000:
        if kind == "candidates":
            # Every byte a v1 magic starting a COMMAND_LONG-length candidate (33 bytes).
            data += bytes([0xFE, 33, 0xFE, 0xFE, 0xFE, mavlink.MAVLINK_MSG_ID_COMMAND_LONG]) * 50
        else:
            data += GARBAGE[kind](rng)
    dec = FcDecoder()
    t0 = time.perf_counter()
    for i in range(0, len(data), 4096):
        dec.decode(0.0, data[i:i + 4096])
    rate = len(data) / (time.perf_counter() - t0)
    check_accounting(dec)
    assert rate > 0.1e6
