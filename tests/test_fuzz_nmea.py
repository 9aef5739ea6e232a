"""Bad input for the NMEA framer and the GNSS decoder, property-based (issue 6).

The generators below take a ``random.Random`` and return bytes; hypothesis draws the
structure of each case (which pieces, in which order, their seeds) so a failure shrinks to
the fewest, simplest pieces, and ``tools/fuzz.py`` runs the same generators at 10⁵ scale.

What a sentence is (``NmeaFramer``): ``$`` + the longest run of printable ASCII other than
``$``/``*`` (at most ``max_length`` characters) + ``*`` + two hex digits, with an address
field (the text before the first comma) of an upper-case letter and three or more
upper-case letters or digits, and a matching XOR checksum. ``reference_sentences`` says
the same with one regular expression over the whole stream; the framer must agree with it
for every input and every chunking.

Loss condition: because ``$`` cannot occur inside a run, a pending run always ends at the
next ``$``, so no garbage before or after a valid sentence can swallow it (not an open
``$``, an unterminated or over-long run, a binary burst, a partial checksum). A valid
sentence is lost exactly when one of its own bytes (``$`` through the second checksum
digit) is changed, removed or has bytes inserted, or when its body is longer than
``max_length``. Garbage adds sentences only if it contains a checksum-valid sentence itself.
"""
from __future__ import annotations

import random
import re
from pathlib import Path

from links.nmea import NmeaFramer, encode_sentence, nmea_checksum

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "nmea"
CAPTURES = ("gpsd_ublox-zed-f9p-nmea.log", "gpsd_ublox-zed-f9r.log", "gpsd_nmea-rtk.log",
            "pyubx2_pygpsdata-MIXED2.log")
MAX_LENGTH = 1024
"""``NmeaFramer``'s default bound on a body."""

BODY_CHARS = "".join(chr(c) for c in range(0x20, 0x7F) if chr(c) not in "$*")
PRINTABLE = bytes(range(0x20, 0x7F))
ADDRESSES = ("GNGGA", "GPGGA", "GNRMC", "GNVTG", "GNGST", "GPGSV", "GLGSV", "GNGSA", "GNZDA", "GNGBS", "PUBX",
             "PCMAG", "PMTK001", "GNTXT")
LINE_ENDS = ("\r\n", "\r\n", "\r\n", "\n", "\r", "")


# --- generators: random.Random -> bytes ------------------------------------------------

def valid_sentence(rng: random.Random, max_body: int = 160) -> bytes:
    """A checksum-valid sentence with a well-formed address, random printable data, a
    checksum in upper or (sometimes) lower case and a random line end (or none)."""
    if rng.random() < 0.8:
        address = rng.choice(ADDRESSES)
    else:
        address = rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ") + "".join(
            rng.choices("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789", k=rng.randint(3, 7)))
    data = "".join(rng.choices(BODY_CHARS, k=rng.randint(0, max(0, max_body - len(address) - 1))))
    body = f"{address},{data}" if data or rng.random() < 0.5 else address
    checksum = nmea_checksum(body)
    if rng.random() < 0.1:
        checksum = checksum.lower()
    return f"${body}*{checksum}{rng.choice(LINE_ENDS)}".encode("ascii")


def _random_bytes(rng: random.Random, n: int) -> bytes:
    return rng.randbytes(n)


def ubx_frame(rng: random.Random) -> bytes:
    """A u-blox UBX frame (``B5 62``, class, id, little-endian length, payload, two
    checksum bytes) whose length field may lie about the payload."""
    n = rng.choice((0, 4, 28, 92, rng.randint(0, 1200)))
    stated = n if rng.random() < 0.7 else rng.randint(0, 65535)
    return b"\xb5\x62" + rng.randbytes(2) + stated.to_bytes(2, "little") + rng.randbytes(n) + rng.randbytes(2)


def rtcm3_frame(rng: random.Random) -> bytes:
    """An RTCM3 frame (``D3``, 6 reserved bits and a 10-bit length, payload, CRC-24Q bytes)
    whose length field may lie about the payload."""
    n = rng.randint(0, 1023)
    stated = n if rng.random() < 0.7 else rng.randint(0, 1023)
    return bytes([0xD3, stated >> 8 & 0x03, stated & 0xFF]) + rng.randbytes(n) + rng.randbytes(3)


def _printable(rng: random.Random, n: int) -> bytes:
    return bytes(rng.choices(PRINTABLE, k=n))


def _body_run(rng: random.Random, n: int) -> bytes:
    return "".join(rng.choices(BODY_CHARS, k=n)).encode("ascii")


GARBAGE = {
    "random_bytes": lambda rng: _random_bytes(rng, rng.randint(1, 400)),
    "random_printable": lambda rng: _printable(rng, rng.randint(1, 400)),
    "ubx": ubx_frame,
    "rtcm3": rtcm3_frame,
    "nul": lambda rng: b"\0" * rng.randint(1, 64),
    "non_ascii": lambda rng: "".join(rng.choices("°µΩ€ä中\u2028\ufeff", k=rng.randint(1, 20))).encode(
        rng.choice(("utf-8", "utf-16"))),
    "high_bytes": lambda rng: bytes(rng.choices(range(0x80, 0x100), k=rng.randint(1, 64))),
    "open_dollar": lambda rng: b"$" + _body_run(rng, rng.randint(0, 60)),
    "open_checksum": lambda rng: b"$" + _body_run(rng, rng.randint(0, 60)) + b"*" + rng.choice((b"", b"4", b"G")),
    "near_max_run": lambda rng: b"$" + _body_run(rng, MAX_LENGTH + rng.randint(-3, 3)),
    "huge_line": lambda rng: _body_run(rng, rng.randint(2000, 20000)),
    "huge_run": lambda rng: b"$" + _body_run(rng, rng.randint(2000, 20000)) + b"*00",
    "dollar_flood": lambda rng: b"$" * rng.randint(1, 300),
    "star_flood": lambda rng: b"*" * rng.randint(1, 300),
    "bad_checksum": lambda rng: _bad_checksum(rng),
    "bad_address": lambda rng: _bad_address(rng),
    "line_ends": lambda rng: bytes(rng.choices(b"\r\n", k=rng.randint(1, 8))),
    "comment": lambda rng: b"# " + _printable(rng, rng.randint(0, 80)) + b"\n",
}
"""Garbage kinds: what sits between sentences on a real port, and worse."""


def _bad_checksum(rng: random.Random) -> bytes:
    good = valid_sentence(rng)
    star = good.rindex(b"*")
    wrong = f"{int(good[star + 1 : star + 3], 16) ^ rng.randint(1, 255):02X}".encode()
    return good[: star + 1] + wrong + good[star + 3 :]


def _bad_address(rng: random.Random) -> bytes:
    """A checksum-valid sentence whose address is not an NMEA address (what a bit flip
    turning a comma into ``$`` leaves: the tail of a sentence)."""
    body = rng.choice(("", "0", "03,S,17030.00668,E", ",,1.05,0.64", "gpgga,1", "GN,1", "A,3", "1GGA,2",
                       "GNG-A,1", "N"))
    return f"${body}*{nmea_checksum(body)}\r\n".encode()


KINDS = ("valid",) * 3 + tuple(GARBAGE)
"""Piece kinds of a generated stream, valid sentences weighted up."""


def piece(kind: str, seed: int) -> bytes:
    rng = random.Random(seed)
    return valid_sentence(rng) if kind == "valid" else GARBAGE[kind](rng)


def chunked(data: bytes, rng: random.Random, max_size: int) -> list[bytes]:
    """``data`` cut at random boundaries into pieces of 1..max_size bytes."""
    out, i = [], 0
    while i < len(data):
        n = rng.randint(1, max_size)
        out.append(data[i : i + n])
        i += n
    return out


_SENTENCE = re.compile(rb"\$([\x20-\x23\x25-\x29\x2b-\x7e]{0,%d})\*([0-9A-Fa-f]{2})" % MAX_LENGTH)
_ADDRESS = re.compile(r"[A-Z][A-Z0-9]{3,}")


def reference_sentences(stream: bytes) -> list[str]:
    """The sentences of a whole stream by the definition in the module docstring, checksum
    written in upper case."""
    out = []
    for m in _SENTENCE.finditer(stream):
        body = m[1].decode("ascii")
        if _ADDRESS.fullmatch(body.split(",", 1)[0]) and nmea_checksum(body) == m[2].decode().upper():
            out.append(f"${body}*{nmea_checksum(body)}")
    return out


def check_accounting(stream: bytes, out: list[str], framer: NmeaFramer) -> None:
    """Every byte and every ``$`` of ``stream`` (all fed to ``framer``) is accounted for."""
    c = framer.counters
    line_ends = stream.count(b"\r") + stream.count(b"\n")
    assert len(stream) == sum(map(len, out)) + c["rejected_bytes"] + c["dropped_bytes"] + line_ends + framer.buffered
    dollars = c["sentences"] + c["bad_checksum"] + c.get("bad_address", 0) + c["too_long"] + c["unterminated"]
    assert stream.count(b"$") == dollars + (framer.buffered > 0)
    assert c["sentences"] == len(out)


# --- framer: accounting, canonical output, addresses -------------------------------------

def test_every_byte_and_every_dollar_is_accounted_for():
    good = encode_sentence("GNGGA,1,2")
    bad = f"$GNGGA,1,2*{int(nmea_checksum('GNGGA,1,2'), 16) ^ 1:02X}\r\n".encode()
    stream = (b"\xb5\x62\x01\x07\r\n" + good + bad + b"$GN\x00GGA*00\r\n" + b"$" + b"A" * 2000 + b"*00\n"
              + b"$GNRMC*4" + good + b"$GNVTG,1")
    framer = NmeaFramer()
    out = [s for i in range(len(stream)) for s in framer.feed(stream[i : i + 1])]
    assert out == [good.decode().strip()] * 2
    c = framer.counters
    assert c["bad_checksum"] == 1 and c["rejected_bytes"] == len(bad) - 2
    assert c["too_long"] == 1 and c["unterminated"] == 2 and framer.buffered == len(b"$GNVTG,1")
    check_accounting(stream, out, framer)


def test_a_checksum_letter_in_lower_case_gives_back_the_sentence_as_sent():
    # A real F9P sentence; bit 5 of the last checksum letter flipped on the wire.
    sent = b"$GNVTG,,T,,M,0.025,N,0.045,K,A*3B"
    assert NmeaFramer().feed(sent[:-1] + b"b\r\n") == [sent.decode()]


def test_the_tail_left_by_a_comma_flipped_into_a_dollar_is_refused():
    # A real F9P sentence with one bit flipped (',' 0x2C -> '$' 0x24): the characters cut
    # off XOR to zero, so the tail carries a matching checksum.
    sent = b"$GNRMC,003956.00,A,4552.65403,S,17030.00668,E,0.025,,120419,,,A,V*07"
    flipped = sent.replace(b"4552.65403,S", b"4552.65$03,S")
    assert nmea_checksum(flipped[flipped.index(b"$", 1) + 1 : -3].decode()) == "07"
    framer = NmeaFramer()
    stream = flipped + b"\r\n" + encode_sentence("03,S") + encode_sentence("gpgga,1") + encode_sentence("GN,1")
    assert framer.feed(stream) == []
    assert framer.counters["bad_address"] == 3 + 1 and framer.counters["unterminated"] == 1
    check_accounting(stream, [], framer)
