"""MAVLink bytes from a PX4 flight controller → typed measurements (``Decoder`` protocol).

Framing is done here, decoding and CRC checking by ``pymavlink.dialects.v20.common.MAVLink``
(MAVLink 1 and 2 frames, signed frames accepted without checking the signature). Unlike
pymavlink's own robust parser, a candidate frame that fails its CRC is skipped by one
byte, not by its claimed length, so a stray 0xFD/0xFE in line noise cannot swallow the
valid frames behind it. The decisions depend only on the byte stream, never on how it was
split into chunks, so decoding is chunking-invariant and replay is exact.

Frames: the FC speaks NED/FRD, measurements come out ENU/FLU (links/frames.py). Time:
FC timestamps (``time_usec``, ``time_boot_ms``; PX4 stamps both with its boot clock) are
mapped onto the process clock by :class:`FcClock`; status messages carry their arrival
time.
"""
from __future__ import annotations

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
        return fc_time + window[0][1]


# --- the decoder -------------------------------------------------------------------------

@dataclass(frozen=True)
class FcDecoderConfig:
    """``target_system``: the FC's MAVLink system id, 0 to learn it (and the autopilot's
    component id) from the first autopilot HEARTBEAT. ``imu_id``: HIGHRES_IMU instance used.
    ``imu_latency_s`` / ``attitude_latency_s``: subtracted from the mapped time (the FC's
    sampling-to-send delay plus the smallest transport delay, if known)."""

    target_system: int = field(default=0, metadata={"range": (0, 255)})
    imu_id: int = field(default=0, metadata={"range": (0, 255)})
    imu_latency_s: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})
    attitude_latency_s: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})
    clock: FcClockConfig = field(default_factory=FcClockConfig)


_MAGIC_V1, _MAGIC_V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_HEADER_V1, _HEADER_V2 = 6, 10
_NOT_AUTOPILOT_TYPES = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                  mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA})


def is_autopilot_heartbeat(msg: mavlink.MAVLink_heartbeat_message) -> bool:
    """True for a flight controller's HEARTBEAT (not a GCS, companion, gimbal, camera ...)."""
    return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_AUTOPILOT_TYPES


class FcDecoder:
    """MAVLink bytes → ``ImuSample``, ``AttitudeSample``, ``FcStatus``, ``CommandAck``,
    ``FcLocalPosition``, ``FcText`` (``Decoder`` protocol, deterministic).

    Only messages of the target system are used; sensor, status and ack messages only from
    its autopilot component. ``own_ids`` = (system, component) we send as: an ack whose
    target fields name someone else is not ours.

    ``counters``: ``bytes``; ``frames`` (valid, any sender), ``mavlink1``/``mavlink2``,
    ``signed``; ``bad_data`` (garbage runs, each counted once however long), ``bad_bytes``
    (bytes skipped), ``bad_crc`` (candidate frames of a known id failing the CRC or length
    checks); ``unknown_id`` (frames of ids the common dialect does not define);
    ``other_system``, ``other_component``, ``before_target`` (before the first autopilot
    HEARTBEAT), ``other_imu``, ``ack_other`` (acks for another sender), ``invalid_values``
    (non-finite or zero-norm); ``clock_resets``. ``message_counts``: valid frames by name.
    """

    def __init__(self, config: FcDecoderConfig | None = None, own_ids: tuple[int, int] = (1, 191)) -> None:
        self.config = config or FcDecoderConfig()
        self.own_ids = own_ids
        self.clock = FcClock(self.config.clock)
        self.counters: dict[str, int] = dict.fromkeys(
            ("bytes", "frames", "mavlink1", "mavlink2", "signed", "bad_data", "bad_bytes", "bad_crc",
             "unknown_id", "other_system", "other_component", "before_target", "other_imu", "ack_other",
             "invalid_values", "clock_resets"), 0)
        self.message_counts: dict[str, int] = {}
        self.target: tuple[int, int] | None = None
        """(system, component) of the autopilot, once learned."""
        self.autopilot: int | None = None
        """MAV_AUTOPILOT of the target (12 = PX4)."""
        self._mav = mavlink.MAVLink(None)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._shadow_end = 0  # stream offset where the last unknown-id frame ends
        self._in_garbage = False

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
            frame = buf[i:i + length]
            try:
                msg = self._mav.decode(frame)
            except mavlink.MAVError:
                if self._base + i >= self._shadow_end:
                    self.counters["bad_crc"] += 1
                self._skip(i, i + 1)
                i += 1
                continue
            if isinstance(msg, mavlink.MAVLink_unknown):
                # Without its CRC_EXTRA an unknown id cannot be checked: it counts as a frame
                # when another frame starts right behind it, but its bytes are still scanned
                # (without counting them as garbage), so noise that happens to look like an
                # unknown frame cannot swallow the valid frames it covers.
                if i + length == n:
                    break
                if buf[i + length] in (_MAGIC_V1, _MAGIC_V2):
                    self.counters["unknown_id"] += 1
                    self._accept(frame)
                    self._shadow_end = max(self._shadow_end, self._base + i + length)
                else:
                    self._skip(i, i + 1)
                i += 1
                continue
            self._accept(frame)
            i += length
            self._handle(t, msg, out)
        del buf[:i]
        self._base += i
        self.counters["clock_resets"] = self.clock.resets
        return out

    def _skip(self, start: int, end: int) -> None:
        """Bytes ``buf[start:end]`` are not a frame; those inside an unknown frame are not garbage."""
        n = end - max(start, min(end, self._shadow_end - self._base))
        if n <= 0:
            return
        self.counters["bad_bytes"] += n
        if not self._in_garbage:
            self._in_garbage = True
            self.counters["bad_data"] += 1

    def _accept(self, frame: bytearray) -> None:
        self._in_garbage = False
        self.counters["frames"] += 1
        if frame[0] == _MAGIC_V2:
            self.counters["mavlink2"] += 1
            if frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
                self.counters["signed"] += 1
        else:
            self.counters["mavlink1"] += 1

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
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)
        accel = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float)
        if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            self.counters["invalid_values"] += 1
            return None
        t_fc = self.clock.update(t, msg.time_usec * 1e-6)
        return ImuSample(t_fc - self.config.imu_latency_s, frd_to_flu(gyro), frd_to_flu(accel))

    def _attitude(self, t: float, msg) -> AttitudeSample | None:
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        norm = float(np.linalg.norm(q))
        if not (np.isfinite(norm) and norm > 0.5):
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
    return _HEADER_V2 + payload + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags & mavlink.MAVLINK_IFLAG_SIGNED else 0)


def _text(raw: bytes | str) -> str:
    return raw.decode("utf-8", errors="replace") if isinstance(raw, (bytes, bytearray)) else str(raw)
