"""MAVLink plumbing of the virtual vehicle: PX4's mode numbers (their ``custom_mode``
packing is ``links.px4_custom_mode``), per-link stream tables, and ``MavlinkInstance``, a
UDP port that packs, batches and receives like one PX4 MAVLink instance.

PX4 runs one MAVLink instance per link, each with its own stream rates (a "mode":
``onboard`` for the companion, ``normal`` for a GCS) changed by ``SET_MESSAGE_INTERVAL``
on that link only. In SITL each instance binds a local UDP port and sends to a fixed
remote port until a peer speaks, then replies to that peer's address. ``MavlinkInstance``
does the same. Messages due in one loop iteration are packed into datagrams of at most
``MAX_DATAGRAM`` bytes (PX4 batches up to the MTU as well): one ``sendto`` per datagram
instead of one per message.

Signing (a key given): like PX4 with signing enforced, the instance signs everything it
sends (link id = instance number) and hands on only messages correctly signed with the key
(``links``' ``SigningVerifier``: signature, then a timestamp newer than the stream's last),
plus the few PX4 accepts unsigned (RADIO_STATUS, ADSB_VEHICLE, COLLISION); the others are
counted by reason (``rx_unsigned``, ``rx_bad_signature``, ``rx_replayed``,
``rx_too_many_streams``) and dropped. Only a datagram with a verified message moves the
peer address, so nobody without the key can redirect the telemetry either.
"""
from __future__ import annotations

import math
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

from pymavlink.dialects.v20 import common as mavlink

from links import (
    PX4_UNSIGNED_ALLOWED, SigningVerifier, advance_signing, enable_signing, signing_timestamp,
)

MAX_DATAGRAM = 1400
"""Bytes per datagram: below an Ethernet MTU, and within MAVSDK's 2 KiB receive buffer."""


class Px4MainMode(IntEnum):
    """PX4 ``custom_main_mode`` (px4_custom_mode.h)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class Px4AutoMode(IntEnum):
    """PX4 ``custom_sub_mode`` of ``AUTO``."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


# Default stream rates (Hz) of PX4's onboard and normal MAVLink modes
# (mavlink_main.cpp), restricted to the messages this vehicle produces.
STREAM_PROFILES: dict[str, dict[int, float]] = {
    "onboard": {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
        mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    },
    "normal": {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 15.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    },
}

STREAMABLE = frozenset(STREAM_PROFILES["onboard"]) | frozenset(STREAM_PROFILES["normal"]) | {
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU}
"""What SET_MESSAGE_INTERVAL can turn on, on either link."""


@dataclass(frozen=True)
class MavlinkPortConfig:
    """One MAVLink UDP link: bound to ``bind_host:local_port`` (0: any free port), sending
    to ``remote_host:remote_port`` until a peer speaks, then to the peer. ``profile``: the
    PX4 MAVLink mode whose default stream rates apply."""

    local_port: int = field(default=14580, metadata={"range": (0, 65535)})
    remote_port: int = field(default=14540, metadata={"range": (1, 65535)})
    remote_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"
    profile: str = field(default="onboard", metadata={"choices": tuple(STREAM_PROFILES)})


class _Stream:
    """Interval (s) and next due time of one message on one link; decimation keeps the
    average rate exact (due advances by the interval) and does not burst after a gap."""

    __slots__ = ("interval", "due")

    def __init__(self, interval: float) -> None:
        self.interval = interval
        self.due = 0.0

    def take(self, t: float, tolerance: float) -> bool:
        """True if a message for time ``t`` is due (within ``tolerance``); schedules the next."""
        if t < self.due - tolerance:
            return False
        self.due += self.interval
        if self.due <= t:
            self.due = t + self.interval
        return True


class MavlinkInstance:
    """A PX4-like MAVLink instance on UDP: stream table, packing with its own sequence
    numbers, batched sending, non-blocking receive. Used by one thread.

    ``signing_key``: enforce and use MAVLink 2 signing (module docstring) as link
    ``link_id``; ``unix_time``: the vehicle's UNIX time (s), for the signing timestamps."""

    def __init__(self, name: str, config: MavlinkPortConfig, system_id: int, component_id: int,
                 signing_key: bytes | None = None, link_id: int = 0,
                 unix_time: Callable[[], float] | None = None) -> None:
        self.name = name
        self.config = config
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # Parsing on its own object: pymavlink would check signatures itself if the packing
        # object's key were on the parser (in an order a forged frame can exploit).
        self._parser = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser.robust_parsing = True
        self._unix_time = unix_time
        self._verifier = None
        if signing_key is not None:
            if unix_time is None:
                raise ValueError("signing needs the vehicle's UNIX time")
            enable_signing(self.mav, signing_key, link_id)
            self._verifier = SigningVerifier(signing_key, signing_timestamp(unix_time()))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.sock.bind((config.bind_host, config.local_port))
        self.sock.setblocking(False)
        self.local_port: int = self.sock.getsockname()[1]
        self.remote: tuple[str, int] = (config.remote_host, config.remote_port)
        self.peer_seen = False
        self.streams: dict[int, _Stream] = {}
        for msg_id in STREAMABLE:
            self.set_interval(msg_id, 0)
        self._out = bytearray()
        self.counters: dict[str, int] = {
            "rx_datagrams": 0, "rx_messages": 0, "rx_bad": 0, **{f"rx_{r}": 0 for r in SigningVerifier.REASONS},
            "tx_messages": 0, "tx_datagrams": 0, "tx_bytes": 0, "tx_errors": 0,
        }

    @property
    def signing(self) -> bool:
        return self._verifier is not None

    def default_rate(self, msg_id: int) -> float:
        return STREAM_PROFILES[self.config.profile].get(msg_id, 0.0)

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 the profile's default, > 0 µs.
        False for a message this vehicle cannot stream."""
        if msg_id not in STREAMABLE:
            return False
        if interval_us < 0:
            self.streams.pop(msg_id, None)
            return True
        if interval_us == 0:
            rate = self.default_rate(msg_id)
            if rate <= 0.0:
                self.streams.pop(msg_id, None)
                return True
            interval = 1.0 / rate
        else:
            interval = interval_us * 1e-6
        stream = self.streams.get(msg_id)
        if stream is None:
            self.streams[msg_id] = _Stream(interval)
        else:
            stream.interval = interval
        return True

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL semantics: -1 disabled, 0 not available, else µs."""
        if msg_id not in STREAMABLE:
            return 0
        stream = self.streams.get(msg_id)
        return -1 if stream is None else int(round(stream.interval * 1e6))

    def next_due(self, msg_ids) -> float:
        """Earliest due time among the streams of ``msg_ids`` that are on (inf if none)."""
        return min((self.streams[i].due for i in msg_ids if i in self.streams), default=math.inf)

    def due(self, msg_id: int, t: float, tolerance: float = 1e-6) -> bool:
        stream = self.streams.get(msg_id)
        return stream is not None and stream.take(t, tolerance)

    def queue(self, msg: mavlink.MAVLink_message) -> None:
        """Pack ``msg`` with this link's sequence number; sent at the next ``flush`` (or
        now, if the datagram is full)."""
        if self._verifier is not None:
            advance_signing(self.mav, signing_timestamp(self._unix_time()), self._verifier.timestamp)
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if len(self._out) + len(data) > MAX_DATAGRAM:
            self.flush()
        self._out += data
        self.counters["tx_messages"] += 1

    def flush(self) -> None:
        if not self._out:
            return
        try:
            self.sock.sendto(self._out, self.remote)
            self.counters["tx_datagrams"] += 1
            self.counters["tx_bytes"] += len(self._out)
        except OSError:
            # Nobody listening (ICMP refused) or a full socket buffer: the datagram is lost,
            # as it would be on a radio link.
            self.counters["tx_errors"] += 1
        self._out.clear()

    def receive(self) -> list[mavlink.MAVLink_message]:
        """Every message that arrived since the last call; bad bytes, and with signing
        unsigned or wrongly signed messages, are counted and dropped."""
        out: list[mavlink.MAVLink_message] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                # A previous datagram's ICMP error surfacing on this socket.
                self.counters["tx_errors"] += 1
                continue
            self.counters["rx_datagrams"] += 1
            verified = self._verifier is None
            for msg in self._parser.parse_buffer(data) or ():
                if isinstance(msg, mavlink.MAVLink_bad_data):
                    self.counters["rx_bad"] += 1
                    continue
                if self._verifier is not None:
                    reason = self._verifier.check(msg.get_msgbuf())
                    if reason is None:
                        verified = True
                    elif not (reason == "unsigned" and msg.get_msgId() in PX4_UNSIGNED_ALLOWED):
                        self.counters[f"rx_{reason}"] += 1
                        continue
                self.counters["rx_messages"] += 1
                out.append(msg)
            if verified:
                self.remote = addr
                self.peer_seen = True

    def close(self) -> None:
        self.sock.close()
