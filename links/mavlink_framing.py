"""MAVLink framing: bytes → (message, frame) pairs, with the checks that make a frame.

Decoding and CRC checking by ``pymavlink.dialects.v20.common.MAVLink`` (MAVLink 1 and 2
frames). Unlike pymavlink's own robust parser, a candidate frame that fails a check is
skipped by one byte, not by its claimed length, so a stray 0xFD/0xFE in line noise cannot
swallow the valid frames behind it. The decisions depend only on the byte stream, never on
how it was split into chunks, so framing is chunking-invariant and replay is exact.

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
"""
from __future__ import annotations

import inspect
import struct

from pymavlink.dialects.v20 import common as mavlink

from .signing import SigningVerifier

_MAGIC_V1, _MAGIC_V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_HEADER_V1, _HEADER_V2 = 6, 10
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN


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


# Extension fields newer than pymavlink's common.xml that PX4 sends (bytes): TIMESYNC's
# target_system/target_component, in every answer to a request. pymavlink decodes the
# fields it knows and ignores the rest; the CRC_EXTRA does not cover extensions.
_NEWER_EXTENSIONS = {mavlink.MAVLINK_MSG_ID_TIMESYNC: 2}
PAYLOAD_LIMITS: dict[int, tuple[int, int]] = {
    i: (base, full + _NEWER_EXTENSIONS.get(i, 0))
    for i, (base, full) in ((i, _payload_limits(c)) for i, c in mavlink.mavlink_map.items())}
"""Message id → (base, full) payload length (bytes) in the common dialect."""


FRAMING_COUNTERS = ("frames", "mavlink1", "mavlink2", "signed", "frame_bytes", "bad_data", "bad_bytes",
                    "bad_length", "bad_crc", "unknown_id", *SigningVerifier.REASONS)
"""What :class:`MavlinkFramer` counts (see :class:`~links.fc_decoder.FcDecoder`)."""


class MavlinkFramer:
    """Bytes → accepted frames (module docstring). ``counters``: the dict the counts of
    :data:`FRAMING_COUNTERS` go to (shared with the owner's). ``verifier``: when given, only
    frames it accepts are returned."""

    def __init__(self, counters: dict[str, int], verifier: SigningVerifier | None = None) -> None:
        for k in FRAMING_COUNTERS:
            counters.setdefault(k, 0)
        self.counters = counters
        self._verifier = verifier
        self._mav = mavlink.MAVLink(None)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._covered_end = 0  # stream offset where the last frame seen (accepted or not) ends
        self._in_garbage = False

    @property
    def buffered(self) -> int:
        """Bytes held back (a frame incomplete so far) and not yet counted anywhere."""
        return len(self._buf) - max(0, min(len(self._buf), self._covered_end - self._base))

    def feed(self, data: bytes) -> list[tuple[mavlink.MAVLink_message | None, bytes]]:
        """The frames ``data`` completes, with their messages, in stream order; frames of ids
        the dialect lacks (delimited by the next magic byte) with None as the message.

        A candidate frame waits until all its claimed bytes are in, so garbage that looks
        like a long header delays the frames behind it by up to 280 bytes of stream.
        """
        buf = self._buf
        buf += data
        out: list[tuple[mavlink.MAVLink_message | None, bytes]] = []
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
                    frame = bytes(buf[i:i + length])
                    # Handed on undecoded (a router forwards what it cannot read): with a key,
                    # only if its signature holds.
                    if self._verifier is None or self._verifier.check(frame) is None:
                        out.append((None, frame))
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
            out.append((msg, bytes(frame)))
        del buf[:i]
        self._base += i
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
