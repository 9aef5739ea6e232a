"""MAVLink bytes from a PX4 flight controller → typed measurements (``Decoder`` protocol).

Framing is done here, decoding and CRC checking by ``pymavlink.dialects.v20.common.MAVLink``
(MAVLink 1 and 2 frames). Unlike pymavlink's own robust parser, a candidate frame that
fails a check is skipped by one byte, not by its claimed length, so a stray 0xFD/0xFE in
line noise cannot swallow the valid frames behind it. The decisions depend only on the
byte stream, never on how it was split into chunks, so decoding is chunking-invariant and
replay is exact.

What a frame is: a magic byte, a header with no incompatibility flag other than "signed",
an id of the common dialect, a payload length that id allows — MAVLink 2 trims trailing
zero bytes (down to one byte, the first is never trimmed) and pymavlink zero-fills them
back; MAVLink 1 carries at least the base fields (the C library sends exactly those,
pymavlink also the extensions) — and a matching CRC (with the id's CRC_EXTRA). With a
signing key (:class:`SigningVerifier`) it must also be signed, correctly, with a timestamp
newer than the last one of its stream. Frames of ids the dialect does not define cannot
be checked (no CRC_EXTRA) and are counted as ``unknown_id`` when another magic byte follows.

Loss condition: only an accepted frame makes the scan jump, over the bytes it was checked
by — its length, or without a key up to its CRC, since an unverified signature could be
anything (a signed frame cut in its signature would otherwise take the next frame's
first 13 bytes for one); a rejected or unknown frame is scanned through byte by byte. So
garbage hides a valid frame exactly when garbage and the start of that frame together
form an acceptable frame: a known id, a length it allows, a matching CRC (2⁻¹⁶ for random
bytes) and, with a key, a valid signature (2⁻⁴⁸). Garbage can delay frames, never more:
a candidate waits until all its claimed bytes are in (at most 280 bytes of stream).

Values that parse but cannot be (non-finite, beyond ``max_gyro_radps`` /
``max_accel_mps2``, a quaternion off unit norm) are counted (``invalid_values``) and never
emitted, so the estimator never sees them.

Frames: the FC speaks NED/FRD, measurements come out ENU/FLU (links/frames.py). Time:
FC timestamps (``time_usec``, ``time_boot_ms``; PX4 stamps both with its boot clock) are
mapped onto the process clock by :class:`FcClock`; status messages carry their arrival
time.
"""
from __future__ import annotations

import hashlib
import hmac
import inspect
import os
import stat
import struct
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from estimator import quaternion as quat
from estimator.measurements import AttitudeSample, ImuSample

from .frames import frd_to_flu, ned_to_enu, q_ned_frd_to_enu_flu

# --- PX4 modes ---------------------------------------------------------------------------
# PX4 packs its mode into HEARTBEAT.custom_mode as main mode << 16 | sub mode << 24
# (src/modules/commander/px4_custom_mode.h).

PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                      8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_POSCTL_SUB_MODES = {1: "ORBIT", 2: "SLOW"}
_PX4_SUB_MODES = {4: PX4_AUTO_SUB_MODES, 3: PX4_POSCTL_SUB_MODES}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT/SET_MODE ``custom_mode`` of a PX4 main/sub mode pair."""
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def px4_mode_name(custom_mode: int) -> str:
    """PX4 mode name (``"OFFBOARD"``, ``"POSCTL"``, ``"AUTO.LOITER"``, ``"POSCTL.ORBIT"`` ...)
    of a ``custom_mode``; ``"UNKNOWN(<custom_mode>)"`` for combinations PX4 does not define."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    subs = _PX4_SUB_MODES.get(main, {})
    if name is None or (sub and sub not in subs) or (main == 4 and not sub):
        return f"UNKNOWN({custom_mode})"
    return f"{name}.{subs[sub]}" if sub else name


PX4_MODES = {px4_mode_name(px4_custom_mode(m)): px4_custom_mode(m) for m in PX4_MAIN_MODES if m != 4}
PX4_MODES |= {f"AUTO.{n}": px4_custom_mode(4, s) for s, n in PX4_AUTO_SUB_MODES.items()}
PX4_MODES |= {f"POSCTL.{n}": px4_custom_mode(3, s) for s, n in PX4_POSCTL_SUB_MODES.items()}
"""Mode name → PX4 ``custom_mode``."""


# --- link status messages ----------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class FcStatus:
    """The autopilot's HEARTBEAT. ``mode``: PX4 mode name (see :func:`px4_mode_name`) when the
    autopilot is PX4, else ``"UNKNOWN(<custom_mode>)"``. ``system_status``: MAV_STATE."""

    t: float
    armed: bool
    mode: str
    custom_mode: int
    system_status: int


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK addressed to us (or to everyone): MAV_CMD ``command``, MAV_RESULT ``result``."""

    t: float
    command: int
    result: int


@dataclass(frozen=True, slots=True)
class FcLocalPosition:
    """The FC's own local position estimate (informational): ``p`` ENU m (3,), ``v`` ENU m/s
    (3,), in the FC's local frame (origin and heading reference are the FC's)."""

    t: float
    p: np.ndarray
    v: np.ndarray


@dataclass(frozen=True, slots=True)
class FcText:
    """STATUSTEXT: MAV_SEVERITY ``severity`` (0 emergency .. 7 debug) and the text."""

    t: float
    severity: int
    text: str


# --- MAVLink 2 signing -------------------------------------------------------------------

SIGNING_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC: signing timestamps count 10 µs units from here."""
SIGNING_KEY_BYTES = 32
PX4_UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE,
                                  mavlink.MAVLINK_MSG_ID_COLLISION})
"""Ids PX4 accepts unsigned while it enforces signing (mavlink_sign_control.cpp)."""
_NEW_STREAM_LAG = 6_000_000  # 1 min in 10 µs: how far a new stream may lag the local timestamp
_MAX_KEY_FILE = 256


class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file, never the key."""


def load_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: either exactly 32 raw bytes, or 64
    hex digits (upper or lower case; whitespace around and between byte pairs allowed,
    e.g. the output of ``openssl rand -hex 32``). Raises :class:`SigningKeyError` when the
    file is missing, is not a regular file, can be read or written by group or others
    (``mode & 0o077``: ``chmod 600`` it), or holds neither form. Messages never quote
    the file's contents."""
    try:
        # O_NONBLOCK: a FIFO put in the key's place must not hang the start-up.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except OSError as e:
        raise SigningKeyError(f"MAVLink signing key {path}: cannot be opened: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)  # of what was opened: no race with a swap after a check by path
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"MAVLink signing key {path}: not a regular file")
        if st.st_mode & 0o077:
            raise SigningKeyError(f"MAVLink signing key {path}: accessible by group or others (mode "
                                  f"{stat.S_IMODE(st.st_mode):04o}); it must be readable by the service "
                                  f"only (chmod 600)")
        data = os.read(fd, _MAX_KEY_FILE + 1)
    finally:
        os.close(fd)
    if len(data) == SIGNING_KEY_BYTES:
        return data
    try:
        key = bytes.fromhex(data.decode("ascii").strip()) if len(data) <= _MAX_KEY_FILE else b""
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"MAVLink signing key {path}: expected 32 raw bytes or 64 hex digits "
                              f"({len(data)} bytes found)")
    return key


def signing_timestamp(unix_s: float) -> int:
    """A UNIX time (s) as a signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 1e5))


def enable_signing(mav: mavlink.MAVLink, key: bytes, link_id: int) -> None:
    """Make ``mav`` sign what it packs, as link ``link_id``. Call :func:`advance_signing`
    before each pack so the timestamps follow the clock."""
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True


def advance_signing(mav: mavlink.MAVLink, *timestamps: int) -> None:
    """The next signed packet's timestamp is at least each of ``timestamps`` (the local
    time now; the newest accepted incoming timestamp, as the signing spec asks); pymavlink
    adds one per packet, which keeps them strictly increasing."""
    mav.signing.timestamp = max(mav.signing.timestamp, *timestamps)


class SigningVerifier:
    """MAVLink 2 signature check of whole frames, in the C library's order (so a forged
    frame cannot move any state): the signature — SHA-256 of key + frame without its last
    6 bytes, first 6 bytes — first, then the timestamp: strictly newer than the last one
    accepted on its stream (link id, system, component), or for a stream not seen yet, at
    most one minute behind the local timestamp. Accepting raises the local timestamp to
    the frame's. At most ``max_streams`` streams are tracked; further new ones are refused
    (only key holders can create streams, so this bounds memory, not access).

    pymavlink's own ``check_signature`` stores a new timestamp before comparing the
    signature, so one forged frame with a far-future timestamp would lock its stream out;
    this is why the check lives here. ``timestamp``: the local timestamp (10 µs units since
    2015), starting at the given value. The key is never shown (``repr``)."""

    REASONS = ("unsigned", "bad_signature", "replayed", "too_many_streams")
    """What :meth:`check` can refuse a frame for."""

    __slots__ = ("_key", "_streams", "_max_streams", "timestamp")

    def __init__(self, key: bytes, timestamp: int = 0, max_streams: int = 64) -> None:
        if len(key) != SIGNING_KEY_BYTES:
            raise SigningKeyError("MAVLink signing key: must be 32 bytes")
        self._key = bytes(key)
        self._streams: dict[tuple[int, int, int], int] = {}
        self._max_streams = max_streams
        self.timestamp = timestamp

    def __repr__(self) -> str:
        return f"SigningVerifier(streams={len(self._streams)}, timestamp={self.timestamp})"

    def check(self, frame: bytes | bytearray) -> str | None:
        """None if the whole frame ``frame`` (framing and CRC already checked) is signed
        and acceptable, else the reason it is not (one of :attr:`REASONS`)."""
        if frame[0] != mavlink.PROTOCOL_MARKER_V2 or not frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            return "unsigned"
        body = bytes(frame[:-6])
        if not hmac.compare_digest(hashlib.sha256(self._key + body).digest()[:6], bytes(frame[-6:])):
            return "bad_signature"
        stream = (frame[-13], frame[5], frame[6])
        ts = int.from_bytes(frame[-12:-6], "little")
        last = self._streams.get(stream)
        if last is None:
            if len(self._streams) >= self._max_streams:
                return "too_many_streams"
            if ts + _NEW_STREAM_LAG < self.timestamp:
                return "replayed"
        elif ts <= last:
            return "replayed"
        self._streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None


# --- time mapping ------------------------------------------------------------------------

@dataclass(frozen=True)
class FcClockConfig:
    """FC time → process clock.

    ``window_s``: span of arrivals over which the lower envelope of (arrival − FC time) is
    taken; long enough to contain a few least-delayed messages, short enough that clock
    drift (≤ 100 ppm: 0.2 ms over 2 s) does not matter. ``backward_tolerance_s``: FC time
    may step back this much without counting as a reboot (``time_boot_ms`` is truncated to
    1 ms and messages of different streams are not sent in timestamp order).
    ``jump_threshold_s``: an offset falling by more than this is a forward clock jump
    (transport delay cannot make it fall).
    """

    window_s: float = field(default=2.0, metadata={"range": (0.01, 60.0), "unit": "s"})
    backward_tolerance_s: float = field(default=0.05, metadata={"range": (0.0, 10.0), "unit": "s"})
    jump_threshold_s: float = field(default=0.25, metadata={"range": (0.001, 100.0), "unit": "s"})


class FcClock:
    """Offset between the FC clock and the process clock, deterministic in its inputs.

    Every stamped message gives ``arrival − fc_time`` = offset + transport delay ≥ offset,
    so the minimum over a sliding window of arrivals (a monotonic deque, O(1) amortised) is
    the offset plus the smallest delay seen. FC time going back by more than the tolerance
    (reboot) or the offset falling by more than the jump threshold resets the map
    (``resets`` counts them). Mapped time = ``fc_time`` + offset.

    Bounds, whatever the FC times (jumps either way, 0, 2⁶⁴−1 µs, stuck): for arrivals that
    do not go back, a mapped time is never after its arrival and never more than
    ``window_s + backward_tolerance_s`` before it — the current sample is in the window,
    and any older offset in it is from an arrival at most ``window_s`` ago with an FC time
    at most the tolerance ahead. It is clamped to the arrival: with FC times far from zero
    (e.g. 2⁶⁴−1 µs ≈ 1.8·10¹³ s) ``fc_time + offset`` rounds by up to a few ms either way.
    """

    def __init__(self, config: FcClockConfig | None = None) -> None:
        self.config = config or FcClockConfig()
        self.resets = 0
        self._window: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing
        self._fc_max: float | None = None

    @property
    def offset(self) -> float | None:
        """Current offset (s): process time = FC time + offset; None before the first sample."""
        return self._window[0][1] if self._window else None

    def update(self, arrival: float, fc_time: float) -> float:
        """Add a sample (arrival on the process clock, FC timestamp, both s) and return the
        process time of ``fc_time``."""
        offset = arrival - fc_time
        if self._fc_max is not None and (
                fc_time < self._fc_max - self.config.backward_tolerance_s
                or (self._window and offset < self._window[0][1] - self.config.jump_threshold_s)):
            self._window.clear()
            self._fc_max = None
            self.resets += 1
        window = self._window
        while window and window[-1][1] >= offset:
            window.pop()
        window.append((arrival, offset))
        while window[0][0] < arrival - self.config.window_s:
            window.popleft()
        self._fc_max = fc_time if self._fc_max is None else max(self._fc_max, fc_time)
        return min(fc_time + window[0][1], arrival)


# --- the decoder -------------------------------------------------------------------------

@dataclass(frozen=True)
class FcDecoderConfig:
    """``target_system``: the FC's MAVLink system id, 0 to learn it (and the autopilot's
    component id) from the first autopilot HEARTBEAT. ``imu_id``: HIGHRES_IMU instance used.
    ``imu_latency_s`` / ``attitude_latency_s``: subtracted from the mapped time (the FC's
    sampling-to-send delay plus the smallest transport delay, if known).
    ``max_gyro_radps`` / ``max_accel_mps2``: an IMU sample with any axis beyond these is
    not a measurement (beyond any FC gyro's or accelerometer's range: 2000 °/s = 35 rad/s,
    32 g); ``quaternion_norm_tolerance``: an attitude quaternion whose norm is further
    from 1 is not one (PX4 sends unit quaternions in float32, off by ~1e-7)."""

    target_system: int = field(default=0, metadata={"range": (0, 255)})
    imu_id: int = field(default=0, metadata={"range": (0, 255)})
    imu_latency_s: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})
    attitude_latency_s: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})
    max_gyro_radps: float = field(default=50.0, metadata={"range": (1.0, 1000.0), "unit": "rad/s"})
    max_accel_mps2: float = field(default=490.0, metadata={"range": (10.0, 10000.0), "unit": "m/s^2"})
    quaternion_norm_tolerance: float = field(default=0.01, metadata={"range": (1e-6, 0.5)})
    clock: FcClockConfig = field(default_factory=FcClockConfig)


_MAGIC_V1, _MAGIC_V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_HEADER_V1, _HEADER_V2 = 6, 10
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_NOT_AUTOPILOT_TYPES = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                  mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA})


def _payload_limits(cls: type[mavlink.MAVLink_message]) -> tuple[int, int]:
    """(base, full) payload bytes of a message: without and with its MAVLink 2 extension
    fields. pymavlink orders extension fields last and gives them defaults in ``__init__``."""
    params = inspect.signature(cls.__init__).parameters
    base = full = 0
    for name, code, count in zip(cls.ordered_fieldnames, cls.native_format.decode()[1:], cls.array_lengths):
        size = struct.calcsize("<" + code) * max(1, count)
        full += size
        if params[name].default is inspect.Parameter.empty:
            base += size
    return base, full


PAYLOAD_LIMITS: dict[int, tuple[int, int]] = {i: _payload_limits(c) for i, c in mavlink.mavlink_map.items()}
"""Message id → (base, full) payload length (bytes) in the common dialect."""


def is_autopilot_heartbeat(msg: mavlink.MAVLink_heartbeat_message) -> bool:
    """True for a flight controller's HEARTBEAT (not a GCS, companion, gimbal, camera ...)."""
    return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_AUTOPILOT_TYPES


class FcDecoder:
    """MAVLink bytes → ``ImuSample``, ``AttitudeSample``, ``FcStatus``, ``CommandAck``,
    ``FcLocalPosition``, ``FcText`` (``Decoder`` protocol, deterministic; module docstring).

    Only messages of the target system are used; sensor, status and ack messages only from
    its autopilot component. ``own_ids`` = (system, component) we send as: an ack whose
    target fields name someone else is not ours. ``signing_key``: when given, only frames
    signed with it are accepted (:class:`SigningVerifier`, starting from local timestamp 0,
    so replay decides alike; the FC's own stream locks in with its first frame).

    ``counters``: ``bytes`` fed; ``frames`` (complete frames, accepted or not: each is
    either in ``message_counts`` or counted as ``unknown_id``, ``unsigned``,
    ``bad_signature``, ``replayed`` or ``too_many_streams``), ``mavlink1``/``mavlink2``,
    ``signed``; ``frame_bytes`` (bytes inside frames), ``bad_bytes`` (bytes skipped),
    ``bad_data`` (garbage runs, each counted once however long) — every byte fed is in
    exactly one of ``frame_bytes``, ``bad_bytes`` and :attr:`buffered`; candidates of a
    known id (outside frames) failing the ``bad_length`` or ``bad_crc`` checks; frames
    dropped for their sender or values: ``other_system``, ``other_component``,
    ``before_target`` (before the first autopilot HEARTBEAT), ``other_imu``, ``ack_other``
    (acks for another sender), ``invalid_values``; ``clock_resets``. ``message_counts``:
    accepted frames by name.
    """

    def __init__(self, config: FcDecoderConfig | None = None, own_ids: tuple[int, int] = (1, 191),
                 signing_key: bytes | None = None) -> None:
        self.config = config or FcDecoderConfig()
        self.own_ids = own_ids
        self.clock = FcClock(self.config.clock)
        self.counters: dict[str, int] = dict.fromkeys(
            ("bytes", "frames", "mavlink1", "mavlink2", "signed", "frame_bytes", "bad_data", "bad_bytes",
             "bad_length", "bad_crc", "unknown_id", *SigningVerifier.REASONS, "other_system", "other_component",
             "before_target", "other_imu", "ack_other", "invalid_values", "clock_resets"), 0)
        self.message_counts: dict[str, int] = {}
        self.target: tuple[int, int] | None = None
        """(system, component) of the autopilot, once learned."""
        self.autopilot: int | None = None
        """MAV_AUTOPILOT of the target (12 = PX4)."""
        self._verifier = None if signing_key is None else SigningVerifier(signing_key)
        self._mav = mavlink.MAVLink(None)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._covered_end = 0  # stream offset where the last frame seen (accepted or not) ends
        self._in_garbage = False

    @property
    def signing(self) -> bool:
        """Signatures are verified (a key was given)."""
        return self._verifier is not None

    @property
    def signing_timestamp(self) -> int:
        """Newest signing timestamp accepted (10 µs since 2015), 0 without signing."""
        return 0 if self._verifier is None else self._verifier.timestamp

    @property
    def buffered(self) -> int:
        """Bytes held back (a frame incomplete so far) and not yet counted anywhere."""
        return len(self._buf) - max(0, min(len(self._buf), self._covered_end - self._base))

    # -- framing --

    def decode(self, t: float, data: bytes) -> list:
        """Feed bytes that arrived at ``t`` (process clock, s); the measurements they complete.

        A candidate frame waits until all its claimed bytes are in, so garbage that looks
        like a long header delays the frames behind it by up to 280 bytes of stream.
        """
        self.counters["bytes"] += len(data)
        buf = self._buf
        buf += data
        out: list = []
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b != _MAGIC_V1 and b != _MAGIC_V2:
                j = _next_magic(buf, i + 1)
                self._skip(i, j)
                i = j
                continue
            if n - i < 3:
                break  # header incomplete
            length = _frame_length(buf, i)
            if length is None:
                self._skip(i, i + 1)  # v2 with unknown incompatibility flags: not a frame
                i += 1
                continue
            if n - i < length:
                break  # frame incomplete
            v2 = b == _MAGIC_V2
            limits = PAYLOAD_LIMITS.get(buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16 if v2 else buf[i + 5])
            if limits is None:
                # Without its CRC_EXTRA an unknown id cannot be checked: it counts as a frame
                # when another frame starts right behind it, but its bytes are still scanned
                # (without counting them as garbage), so noise that happens to look like an
                # unknown frame cannot swallow the valid frames it covers.
                if i + length == n:
                    break
                if buf[i + length] in (_MAGIC_V1, _MAGIC_V2):
                    self._frame(i, length, b, buf[i + 2] if v2 else 0)
                    self.counters["unknown_id"] += 1
                else:
                    self._skip(i, i + 1)
                i += 1
                continue
            # MAVLink 2 trims trailing zeros down to one byte; MAVLink 1 has all base fields.
            if not (1 if v2 else limits[0]) <= buf[i + 1] <= limits[1]:
                self._candidate_failed("bad_length", i)
                i += 1
                continue
            frame = buf[i:i + length]
            try:
                msg = self._mav.decode(frame)
            except mavlink.MAVError:
                self._candidate_failed("bad_crc", i)
                i += 1
                continue
            if self._verifier is not None:
                reason = self._verifier.check(frame)
                if reason is not None:
                    # A frame, but not trusted to hide what it covers: scanned through.
                    self._frame(i, length, b, frame[2] if v2 else 0)
                    self.counters[reason] += 1
                    i += 1
                    continue
            self._frame(i, length, b, frame[2] if v2 else 0)
            # Unverified, a signature is 13 bytes anyone could have put there (the CRC
            # ends before it): a signed frame cut short in it would take the next frame's
            # first bytes as its signature. So without a key the scan goes on where the
            # CRC ends.
            unverified = v2 and frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and self._verifier is None
            i += length - _SIGNATURE_LEN if unverified else length
            self._handle(t, msg, out)
        del buf[:i]
        self._base += i
        self.counters["clock_resets"] = self.clock.resets
        return out

    def _candidate_failed(self, reason: str, i: int) -> None:
        """A candidate at ``buf[i]`` is not a frame: one byte skipped; counted under
        ``reason`` unless it lies inside a frame already seen (it is not noise then)."""
        if self._base + i >= self._covered_end:
            self.counters[reason] += 1
        self._skip(i, i + 1)

    def _skip(self, start: int, end: int) -> None:
        """Bytes ``buf[start:end]`` are not a frame; those inside a frame seen are not garbage."""
        n = end - max(start, min(end, self._covered_end - self._base))
        if n <= 0:
            return
        self.counters["bad_bytes"] += n
        if not self._in_garbage:
            self._in_garbage = True
            self.counters["bad_data"] += 1

    def _frame(self, i: int, length: int, magic: int, flags: int = 0) -> None:
        """A complete frame at ``buf[i:i + length]``: counted, its bytes covered."""
        self._in_garbage = False
        c = self.counters
        c["frames"] += 1
        start, end = self._base + i, self._base + i + length
        new = end - max(start, self._covered_end)
        if new > 0:
            c["frame_bytes"] += new
            self._covered_end = end
        if magic == _MAGIC_V2:
            c["mavlink2"] += 1
            if flags & mavlink.MAVLINK_IFLAG_SIGNED:
                c["signed"] += 1
        else:
            c["mavlink1"] += 1

    # -- messages --

    def _handle(self, t: float, msg, out: list) -> None:
        name = msg.get_type()
        self.message_counts[name] = self.message_counts.get(name, 0) + 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.target is None:
            if (name == "HEARTBEAT" and is_autopilot_heartbeat(msg)
                    and self.config.target_system in (0, src[0])):
                self.target = src
            else:
                self.counters["before_target"] += 1
                return
        if src[0] != self.target[0]:
            self.counters["other_system"] += 1
            return
        if name == "STATUSTEXT":
            out.append(FcText(t, int(msg.severity), _text(msg.text)))
            return
        if src[1] != self.target[1]:
            self.counters["other_component"] += 1
            return
        handler = _HANDLERS.get(name)
        if handler is not None:
            m = handler(self, t, msg)
            if m is not None:
                out.append(m)

    def _heartbeat(self, t: float, msg) -> FcStatus | None:
        if not is_autopilot_heartbeat(msg):
            self.counters["other_component"] += 1
            return None
        self.autopilot = int(msg.autopilot)
        custom = int(msg.custom_mode)
        mode = px4_mode_name(custom) if msg.autopilot == mavlink.MAV_AUTOPILOT_PX4 else f"UNKNOWN({custom})"
        return FcStatus(t, bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), mode, custom,
                        int(msg.system_status))

    def _imu(self, t: float, msg) -> ImuSample | None:
        if msg.id != self.config.imu_id:
            self.counters["other_imu"] += 1
            return None
        gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
        accel = (msg.xacc, msg.yacc, msg.zacc)
        g, a = self.config.max_gyro_radps, self.config.max_accel_mps2
        # abs(v) <= limit is False for NaN as well as for inf and absurd values.
        if not (all(abs(v) <= g for v in gyro) and all(abs(v) <= a for v in accel)):
            self.counters["invalid_values"] += 1
            return None
        t_fc = self.clock.update(t, msg.time_usec * 1e-6)
        return ImuSample(t_fc - self.config.imu_latency_s, frd_to_flu(np.array(gyro, dtype=float)),
                         frd_to_flu(np.array(accel, dtype=float)))

    def _attitude(self, t: float, msg) -> AttitudeSample | None:
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        norm = float(np.linalg.norm(q))
        if not abs(norm - 1.0) <= self.config.quaternion_norm_tolerance:
            self.counters["invalid_values"] += 1
            return None
        t_fc = self.clock.update(t, msg.time_boot_ms * 1e-3)
        q_enu = quat.normalize(q_ned_frd_to_enu_flu(q / norm))
        return AttitudeSample(t_fc - self.config.attitude_latency_s, q_enu)

    def _local_position(self, t: float, msg) -> FcLocalPosition | None:
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            self.counters["invalid_values"] += 1
            return None
        return FcLocalPosition(self.clock.update(t, msg.time_boot_ms * 1e-3), ned_to_enu(p), ned_to_enu(v))

    def _ack(self, t: float, msg) -> CommandAck | None:
        # COMMAND_ACK's target fields are MAVLink 2 extensions: 0 when absent (MAVLink 1).
        if msg.target_system not in (0, self.own_ids[0]) or msg.target_component not in (0, self.own_ids[1]):
            self.counters["ack_other"] += 1
            return None
        return CommandAck(t, int(msg.command), int(msg.result))


_HANDLERS = {
    "HEARTBEAT": FcDecoder._heartbeat,
    "HIGHRES_IMU": FcDecoder._imu,
    "ATTITUDE_QUATERNION": FcDecoder._attitude,
    "LOCAL_POSITION_NED": FcDecoder._local_position,
    "COMMAND_ACK": FcDecoder._ack,
}


def _next_magic(buf: bytearray, start: int) -> int:
    """Index of the next 0xFD/0xFE at or after ``start``, else ``len(buf)``."""
    a, b = buf.find(_MAGIC_V1, start), buf.find(_MAGIC_V2, start)
    if a < 0:
        return b if b >= 0 else len(buf)
    return a if b < 0 else min(a, b)


def _frame_length(buf: bytearray, i: int) -> int | None:
    """Total length of the frame starting at ``buf[i]`` (a magic byte, 3 header bytes
    present), or None when its header is impossible."""
    payload = buf[i + 1]
    if buf[i] == _MAGIC_V1:
        return _HEADER_V1 + payload + 2
    flags = buf[i + 2]
    if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
        return None
    return _HEADER_V2 + payload + 2 + (_SIGNATURE_LEN if flags & mavlink.MAVLINK_IFLAG_SIGNED else 0)


def _text(raw: bytes | str) -> str:
    return raw.decode("utf-8", errors="replace") if isinstance(raw, (bytes, bytearray)) else str(raw)
