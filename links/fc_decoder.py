"""MAVLink bytes from a PX4 flight controller → typed measurements (``Decoder`` protocol).

Framing (and with a key, the signature check) is ``links.mavlink_framing``; this module
picks the target FC's messages and turns them into measurements and link messages
(``links.fc_messages``).

Values that parse but cannot be (non-finite, beyond ``max_gyro_radps`` /
``max_accel_mps2``, a quaternion off unit norm) are counted (``invalid_values``) and never
emitted, so the estimator never sees them.

Frames: the FC speaks NED/FRD, measurements come out ENU/FLU (links/frames.py). Time:
FC timestamps (``time_usec``, ``time_boot_ms``; PX4 stamps both with its boot clock, and
TIMESYNC with the same one) are mapped onto the process clock by
:class:`~links.timesync.FcClock`: the TIMESYNC fit once converged, else the lower envelope
of arrival − FC time. Answers to our TIMESYNC requests feed the fit; the FC's requests come
out as ``TimesyncRequest`` for the link to answer. Status messages carry their arrival time.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from estimator import quaternion as quat
from estimator.measurements import AttitudeSample, ImuSample

from .clockmap import ClockMapConfig
from .fc_messages import CommandAck, FcLocalPosition, FcStatus, FcText, TimesyncRequest
from .frames import frd_to_flu, ned_to_enu, q_ned_frd_to_enu_flu
from .mavlink_framing import MavlinkFramer
from .px4 import px4_mode_name
from .signing import SigningVerifier
from .timesync import FcClock, TimeSync, TimesyncConfig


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
    clock: ClockMapConfig = field(default_factory=ClockMapConfig)
    timesync: TimesyncConfig = field(default_factory=TimesyncConfig)


_NOT_AUTOPILOT_TYPES = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                  mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA})


def is_autopilot_heartbeat(msg: mavlink.MAVLink_heartbeat_message) -> bool:
    """True for a flight controller's HEARTBEAT (not a GCS, companion, gimbal, camera ...)."""
    return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_AUTOPILOT_TYPES


class FcDecoder:
    """MAVLink bytes → ``ImuSample``, ``AttitudeSample``, ``FcStatus``, ``CommandAck``,
    ``FcLocalPosition``, ``FcText``, ``TimesyncRequest`` (``Decoder`` protocol, deterministic;
    module docstring). TIMESYNC answers go to :attr:`timesync` (a ``TimeSync``).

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
        self.timesync = TimeSync(self.config.timesync)
        self.clock = FcClock(self.config.clock, self.timesync)
        self.counters: dict[str, int] = dict.fromkeys(("bytes",), 0)
        self._verifier = None if signing_key is None else SigningVerifier(signing_key)
        self._framer = MavlinkFramer(self.counters, self._verifier)
        self.counters.update(dict.fromkeys(("other_system", "other_component", "before_target", "other_imu",
                                            "ack_other", "invalid_values", "clock_resets"), 0))
        self.message_counts: dict[str, int] = {}
        self.target: tuple[int, int] | None = None
        """(system, component) of the autopilot, once learned."""
        self.autopilot: int | None = None
        """MAV_AUTOPILOT of the target (12 = PX4)."""
        self.collect_frames = False
        """Keep the accepted frames of each ``decode`` call in :attr:`frames` (for forwarding)."""
        self.frames: list[bytes] = []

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
        return self._framer.buffered

    def decode(self, t: float, data: bytes) -> list:
        """Feed bytes that arrived at ``t`` (process clock, s); the measurements they complete
        (a frame waits for all its bytes: ``links.mavlink_framing``)."""
        self.counters["bytes"] += len(data)
        out: list = []
        frames = self._framer.feed(data)
        if self.collect_frames:
            self.frames = [frame for _, frame in frames]
        for msg, _ in frames:
            if msg is not None:
                self._handle(t, msg, out)
        self.counters["clock_resets"] = self.clock.resets
        return out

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

    def _timesync(self, t: float, msg) -> TimesyncRequest | None:
        if msg.tc1 == 0:
            return TimesyncRequest(t, int(msg.ts1))
        self.timesync.on_response(t, int(msg.tc1), int(msg.ts1))
        return None


_HANDLERS = {
    "HEARTBEAT": FcDecoder._heartbeat,
    "HIGHRES_IMU": FcDecoder._imu,
    "ATTITUDE_QUATERNION": FcDecoder._attitude,
    "LOCAL_POSITION_NED": FcDecoder._local_position,
    "COMMAND_ACK": FcDecoder._ack,
    "TIMESYNC": FcDecoder._timesync,
}


def _text(raw: bytes | str) -> str:
    return raw.decode("utf-8", errors="replace") if isinstance(raw, (bytes, bytearray)) else str(raw)
