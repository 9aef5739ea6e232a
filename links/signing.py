"""MAVLink 2 message signing: the key file, the outgoing signing state, and the check of
incoming frames (:class:`SigningVerifier`)."""
from __future__ import annotations

import hashlib
import hmac
import os
import stat

from pymavlink.dialects.v20 import common as mavlink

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
