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

import datetime as dt
import functools
import math
import random
import re
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator import FixQuality
from links.nmea import (
    HEIGHT_RANGE_M, GnssDecoder, GnssDecoderConfig, NmeaFramer, encode_sentence, nmea_checksum, seconds_of_day,
)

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
    "open_checksum": lambda rng: b"$" + _body_run(rng, rng.randint(0, 60)) + b"*" + rng.choice(
        (b"", b"4", b"G", b"\r\n", b"4\n")),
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


NUMBERS = ("nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e9", "-1", "0", "-0", "0.0", "1e308", "1e309", "-1e309",
           "1e-400", "9" * 400, "1_0", " 1", "+5", "0x10", "1.2.3", "", "12", "0.64", "545.4")
"""Numeric field values: garbage, non-finite, absurd, and a few ordinary ones."""
WRONG = {
    "time": ("256161", "236060.5", "235960", "12345", "123456e9", "1234567", "nan", "", "12:34:56", "-12345"),
    "lat": ("9500.000", "9000.0001", "4861.5", "0", "", "nan", "-4807.0", "4807", "4807.038e3", "00000.0000"),
    "lat_dir": ("X", "", "n", "NS"),
    "lon": ("20000.000", "18000.0001", "01160.0", "0", "", "inf", "-01131.0", "01131"),
    "lon_dir": ("Q", "", "e", "EW"),
    "quality": ("7", "8", "9", "", "x", "-1", "10", "04"),
    "number": NUMBERS,
    "date": ("320219", "290223", "000000", "311399", "1170", "", "999999", "31022a"),
    "course": NUMBERS + ("360.0", "400", "-10", "054.7"),
}
"""Wrong values per field kind."""
GOOD = {"time": "123519.00", "lat": "4807.03800", "lat_dir": "N", "lon": "01131.00000", "lon_dir": "E",
        "quality": "4", "number": "0.9", "date": "230394", "course": "054.7"}
FIX_LAYOUT = {
    "GGA": ("time", "lat", "lat_dir", "lon", "lon_dir", "quality", "number", "number", "number", "M", "number", "M",
            "", ""),
    "RMC": ("time", "A", "lat", "lat_dir", "lon", "lon_dir", "number", "course", "date", "", "", "R", "V"),
    "VTG": ("course", "T", "", "M", "number", "N", "number", "K", "R"),
    "GST": ("time", "number", "number", "number", "number", "number", "number", "number"),
    "PUBX": ("00", "time", "lat", "lat_dir", "lon", "lon_dir", "number", "G3", "number", "number", "number",
             "course", "number", "", "number", "number", "number", "number", "0", "0"),
}
"""Field layout of the fix-contributing sentences: a field kind, or a literal."""


def fix_sentence(rng: random.Random, kind: str, time: str, p_wrong: float) -> bytes:
    """A checksum-valid fix-contributing sentence of ``kind`` at UTC ``time`` whose fields
    are each wrong with probability ``p_wrong``; if that is not 0, sometimes cut short or
    given extra fields."""
    fields = []
    for f in FIX_LAYOUT[kind]:
        if f not in GOOD:
            fields.append(f)
        elif rng.random() < p_wrong:
            fields.append(rng.choice(WRONG[f]))
        else:
            fields.append(time if f == "time" else GOOD[f])
    if p_wrong and rng.random() < 0.05:
        fields = fields[: rng.randrange(len(fields))]
    elif p_wrong and rng.random() < 0.05:
        fields += ["1"] * rng.randint(1, 5)
    talker = "" if kind == "PUBX" else rng.choice(("GN", "GP", "GL"))
    return encode_sentence(",".join([talker + kind, *fields]))


def fix_epochs(rng: random.Random, n: int, p_wrong: float) -> bytes:
    """``n`` receiver epochs, 0.1 s apart, each a random subset of GGA, RMC, VTG, GST and
    PUBX,00 in a random order, their fields wrong with probability ``p_wrong``."""
    out = []
    tod = rng.uniform(0.0, 86400.0)
    for _ in range(n):
        tod = (tod + 0.1) % 86400.0
        h, rem = divmod(round(tod * 100), 360000)
        m, cs = divmod(rem, 6000)
        time = f"{h:02d}{m:02d}{cs // 100:02d}.{cs % 100:02d}"
        kinds = [k for k in FIX_LAYOUT if k == "GGA" or rng.random() < 0.6]
        rng.shuffle(kinds)
        out += [fix_sentence(rng, k, time, p_wrong) for k in kinds]
    return b"".join(out)


def sentence(kind: str, time: str = "120000.00", **override: str) -> bytes:
    """A fix-contributing sentence with good values, data field ``i`` set to
    ``override[f"f{i}"]``."""
    fields = [time if f == "time" else GOOD.get(f, f) for f in FIX_LAYOUT[kind]]
    for key, value in override.items():
        fields[int(key[1:])] = value
    return encode_sentence(",".join([("" if kind == "PUBX" else "GN") + kind, *fields]))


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


def canonical(sentence: bytes) -> str:
    """``$body*HH`` of a generated sentence (line end dropped, checksum in upper case)."""
    star = sentence.rindex(b"*")
    body = sentence[1:star].decode("ascii")
    return f"${body}*{nmea_checksum(body)}"


def expected_sentences(pieces: list[tuple[str, bytes]]) -> list[str]:
    """What a stream of pieces must frame to: every valid piece, in order, and between
    them whatever each stretch of consecutive garbage pieces frames to on its own."""
    out: list[str] = []
    garbage = b""
    for kind, data in pieces + [("valid", b"")]:
        if kind != "valid":
            garbage += data
            continue
        out += reference_sentences(garbage)
        garbage = b""
        if data:
            out.append(canonical(data))
    return out


@functools.lru_cache(maxsize=None)
def capture(name: str) -> bytes:
    path = REAL / name
    if not path.exists():
        pytest.skip(f"real capture {path} not available")
    return path.read_bytes()


def sentence_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every sentence of a clean capture, ``$`` to the last checksum digit."""
    return [(m.start(), m.end()) for m in _SENTENCE.finditer(data)]


CORRUPTIONS = ("flip", "truncate", "duplicate", "burst")


def corrupt(data: bytes, spans: list[tuple[int, int]], rng: random.Random, mode: str,
            n: int) -> tuple[bytes, set[int]]:
    """``data`` with ``n`` corruptions of ``mode`` (``mixed``: any), and the indices of the
    sentences they touched. ``flip``: one bit of one byte of a sentence, at most one per
    sentence; ``truncate``: a sentence loses its end (from a random byte to its last
    checksum digit); ``duplicate``: a random slice of the stream (up to 3 kB) is inserted
    again at a random place; ``burst``: a UBX, RTCM3 or random-byte burst is inserted at a
    random place. An insertion touches the sentence it lands strictly inside of."""
    buf = bytearray(data)
    starts = [a for a, _ in spans]
    edits: list[tuple[int, int, bytes]] = []  # (position, bytes removed, bytes inserted)
    touched: set[int] = set()
    for _ in range(n):
        m = rng.choice(CORRUPTIONS) if mode == "mixed" else mode
        if m in ("flip", "truncate"):
            k = rng.randrange(len(spans))
            if k in touched:
                continue
            a, b = spans[k]
            touched.add(k)
            if m == "flip":
                i = rng.randrange(a, b)
                edits.append((i, 1, bytes([buf[i] ^ 1 << rng.randrange(8)])))
            else:
                i = rng.randrange(a + 1, b)
                edits.append((i, b - i, b""))
        else:
            p = rng.randrange(len(buf) + 1)
            if m == "duplicate":
                x = rng.randrange(len(buf))
                insert = bytes(buf[x : x + rng.randint(1, 3000)])
            else:
                insert = rng.choice((ubx_frame, rtcm3_frame, GARBAGE["random_bytes"]))(rng)
            k = _bisect_right(starts, p) - 1
            if k >= 0 and spans[k][0] < p < spans[k][1]:
                if k in touched:
                    continue
                touched.add(k)
            edits.append((p, 0, insert))
    for i, removed, inserted in sorted(edits, key=lambda e: e[0], reverse=True):
        buf[i : i + removed] = inserted
    return bytes(buf), touched


def _bisect_right(values: list[int], x: int) -> int:
    lo, hi = 0, len(values)
    while lo < hi:
        mid = (lo + hi) // 2
        if x < values[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


def flip_prefix(sentence: str, originals: set[bytes]) -> bool:
    """True if ``sentence`` is ``$P*HH`` cut from an original ``$PcHH…`` by one bit flip
    that turned ``c`` into ``*`` (``c`` one of ``. + ( " : j``) where the XOR of ``P``
    happens to be ``HH``: the one single-flip corruption a checksum cannot catch and the
    framer cannot see without waiting for the line end."""
    head, hh = sentence[:-3].encode(), sentence[-2:].encode()
    n = len(head)
    return any(o.startswith(head) and len(o) > n + 2 and bin(o[n] ^ 0x2A).count("1") == 1
               and o[n + 1 : n + 3].upper() == hh for o in originals)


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


@pytest.mark.parametrize("tail", [b"*\r\n", b"*\n", b"*4\r", b"*G", b"*4$"])
def test_a_checksum_cut_by_a_line_end_is_refused_at_once_not_held(tail):
    stream = b"$GNGGA,1,2" + tail
    framer = NmeaFramer()
    assert [s for i in range(len(stream)) for s in framer.feed(stream[i : i + 1])] == []
    assert framer.counters["unterminated"] == 1 and framer.buffered == (1 if tail.endswith(b"$") else 0)
    check_accounting(stream, [], framer)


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



# --- framer: properties over generated streams -------------------------------------------

PIECES = st.lists(st.tuples(st.sampled_from(KINDS), st.integers(0, 2**32 - 1)), max_size=24)


def fast(max_examples: int) -> settings:
    """Hypothesis settings for these tests: sized so the three fuzz files run in ~20 s on
    a loaded 2-core machine (``tools/fuzz.py`` is where the 10⁵-case runs are)."""
    return settings(max_examples=max_examples, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def framer_stats(framer: NmeaFramer) -> Counter:
    c = framer.counters
    keys = ("sentences", "bad_checksum", "bad_address", "too_long", "unterminated", "dropped_bytes", "rejected_bytes")
    return Counter({k: c[k] for k in keys}) + Counter(buffered=framer.buffered)


def in_order(wanted: list, got: list) -> int:
    """How many of ``wanted`` occur in ``got`` in the same order."""
    n = i = 0
    for w in wanted:
        try:
            i = got.index(w, i) + 1
        except ValueError:
            continue
        n += 1
    return n


def framer_case(pieces: list[tuple[str, int]], chunk_seed: int, max_chunk: int) -> Counter:
    """A generated stream through the framer at a random chunking: the output is the
    reference's, and the valid pieces in order among what each stretch of garbage frames
    to alone; the buffer stays bounded; every byte and ``$`` is accounted for."""
    parts = [(kind, piece(kind, seed)) for kind, seed in pieces]
    stream = b"".join(data for _, data in parts)
    framer = NmeaFramer()
    out = []
    for chunk in chunked(stream, random.Random(chunk_seed), max(max_chunk, len(stream) // 2000)):
        out += framer.feed(chunk)
        assert framer.buffered <= MAX_LENGTH + 3
    assert out == expected_sentences(parts)
    assert out == reference_sentences(stream)
    check_accounting(stream, out, framer)
    valid = [canonical(data) for kind, data in parts if kind == "valid"]
    return framer_stats(framer) + Counter(bytes=len(stream), expected=len(valid), recovered=in_order(valid, out))


def random_bytes_case(data: bytes, chunk_seed: int, max_chunk: int) -> Counter:
    """Arbitrary bytes: framed as the reference says, the same whole and cut anywhere,
    every byte accounted for; the decoder raises nothing and emits only sane fixes."""
    whole = NmeaFramer()
    expected = whole.feed(data)
    split = NmeaFramer()
    out = [s for chunk in chunked(data, random.Random(chunk_seed), max_chunk) for s in split.feed(chunk)]
    assert out == expected == reference_sentences(data)
    assert split.counters == whole.counters and split.buffered == whole.buffered
    check_accounting(data, out, split)
    fixes, _ = decode_checked(data, GnssDecoderConfig(), max_chunk)
    return framer_stats(split) + Counter(bytes=len(data), fixes=len(fixes))


@fast(400)
@given(pieces=PIECES, chunk_seed=st.integers(0, 2**32 - 1), max_chunk=st.sampled_from((1, 5, 64, 4096)))
def test_framer_recovers_every_valid_sentence_whatever_surrounds_it(pieces, chunk_seed, max_chunk):
    framer_case(pieces, chunk_seed, max_chunk)


@fast(300)
@given(data=st.binary(max_size=4000), chunk_seed=st.integers(0, 2**32 - 1), max_chunk=st.sampled_from((1, 7, 300)))
def test_framer_and_decoder_take_any_bytes_at_any_chunking(data, chunk_seed, max_chunk):
    random_bytes_case(data, chunk_seed, max_chunk)


@pytest.mark.parametrize("kind", ["random_bytes", "random_printable", "dollar_flood", "huge_run", "ubx"])
def test_framer_work_is_linear_in_the_input(kind):
    """No hang: the buffer never holds more than one bounded run, and 1 MB of garbage goes
    through faster than any serial line delivers it (measured 60-180 MB/s for random bytes
    or printable text and 0.45-0.9 MB/s for the worst case, a flood of ``$`` (256 kB of it
    here), on this loaded machine; 921600 Bd is 0.09 MB/s)."""
    rng = random.Random(kind)
    data = b""
    while len(data) < (1 << 18 if kind == "dollar_flood" else 1 << 20):
        data += GARBAGE[kind](rng)
    framer = NmeaFramer()
    out = []
    t0 = time.perf_counter()
    for i in range(0, len(data), 4096):
        out += framer.feed(data[i : i + 4096])
        assert framer.buffered <= MAX_LENGTH + 3
    rate = len(data) / (time.perf_counter() - t0)
    check_accounting(data, out, framer)
    assert rate > (0.1e6 if kind == "dollar_flood" else 1e6)



# --- framer: real captures with random corruption ----------------------------------------

def capture_case(name: str, seed: int, mode: str, n: int) -> Counter:
    """A real capture with ``n`` corruptions of ``mode``: every sentence none landed in is
    recovered (as often as it was sent), at least (sentences − touched) originals come out,
    and with one flip per sentence nothing else passes but a ``flip_prefix``."""
    data = capture(name)
    spans = sentence_spans(data)
    originals = [data[a:b] for a, b in spans]
    corrupted, touched = corrupt(data, spans, random.Random(seed), mode, n)
    framer = NmeaFramer()
    out = framer.feed(corrupted)
    check_accounting(corrupted, out, framer)
    recovered = Counter(s.encode() for s in out)
    untouched = Counter(originals[k] for k in range(len(spans)) if k not in touched)
    assert not untouched - recovered
    assert sum(recovered[o] for o in set(originals)) >= len(spans) - len(touched)
    strays = [s for s in out if s.encode() not in set(originals)]
    prefixes = sum(flip_prefix(s, set(originals)) for s in strays)
    if mode == "flip":
        assert prefixes == len(strays)
    return framer_stats(framer) + Counter(
        bytes=len(corrupted), expected=sum(untouched.values()), recovered=sum((untouched & recovered).values()),
        strays=len(strays), flip_prefixes=prefixes, **{f"strays_{mode}": len(strays)})


@pytest.mark.parametrize("name", CAPTURES)
@fast(15)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(CORRUPTIONS + ("mixed",)), n=st.integers(1, 60))
def test_corrupted_captures_lose_only_the_sentences_touched(name, seed, mode, n):
    capture_case(name, seed, mode, n)


def test_the_flip_prefix_case_is_what_the_checksum_cannot_catch():
    # A real Trimble GGA; its '.' in the altitude flipped into '*' (0x2E -> 0x2A) leaves a
    # sentence ending in the altitude's first decimals, whose checksum the prefix matches.
    sent = b"$GPGGA,132829.30,4134.49937028,N,09345.03477333,W,2,09,1.0,279.525,M,-31.442,M,14.2,0133*49"
    flipped = sent.replace(b"279.525", b"279*525")
    (out,) = NmeaFramer().feed(flipped + b"\r\n")
    assert out == "$GPGGA,132829.30,4134.49937028,N,09345.03477333,W,2,09,1.0,279*52"
    assert flip_prefix(out, {sent})



# --- GNSS decoder: never raises, never emits a wrong value --------------------------------

def check_fix(fix, config: GnssDecoderConfig) -> None:
    """A fix the estimator may ingest: finite everywhere, lat/lon/height in range (longitude
    to ±181°: an antimeridian crossing written unwrapped), σ ≥ the floor, a valid quality
    at or above the configured minimum."""
    lat, lon, h = fix.lla
    assert np.all(np.isfinite(fix.lla)) and abs(lat) <= math.pi / 2 and abs(lon) <= math.radians(181.0)
    assert HEIGHT_RANGE_M[0] <= h <= HEIGHT_RANGE_M[1]
    assert fix.position.shape == (3,) and np.all(np.isfinite(fix.position)) and math.isfinite(fix.t)
    assert fix.sigma.shape == (3,) and np.all(np.isfinite(fix.sigma)) and np.all(fix.sigma >= config.sigma_floor_m)
    assert fix.fix_quality != FixQuality.INVALID and fix.fix_quality >= config.min_fix_quality
    assert fix.velocity is None or (fix.velocity.shape == (2,) and np.all(np.isfinite(fix.velocity)))
    assert math.isfinite(fix.velocity_sigma) and fix.velocity_sigma > 0.0
    assert isinstance(fix.satellites, int) and fix.satellites >= 0
    assert fix.utc_time is None or math.isfinite(fix.utc_time)


def decode_checked(data: bytes, config: GnssDecoderConfig, chunk: int = 4096) -> tuple[list, GnssDecoder]:
    """Fixes of ``data`` fed in ``chunk``-byte reads, each checked, and the decoder."""
    decoder = GnssDecoder(config)
    fixes = [f for i in range(0, len(data), chunk) for f in decoder.decode(0.01 * i, data[i : i + chunk])]
    for f in fixes:
        check_fix(f, config)
    return fixes, decoder


DECODER_COUNTERS = ("fixes", "invalid_fixes", "below_min_quality", "parse_errors", "implausible_fixes", "jumps",
                    "bad_fields", "late_sentences")


def decoder_stats(decoder: GnssDecoder) -> Counter:
    return Counter({k: decoder.counters[k] for k in DECODER_COUNTERS})


def one_fix(*sentences: bytes, config: GnssDecoderConfig | None = None) -> tuple[list, dict[str, int]]:
    """Fixes and counters of one epoch's sentences, closed by a GST 1 s later (which opens
    an epoch of its own and makes no fix)."""
    config = config or GnssDecoderConfig()
    decoder = GnssDecoder(config)
    fixes = decoder.decode(0.0, b"".join(sentences) + sentence("GST", "120001.00"))
    for f in fixes:
        check_fix(f, config)
    return fixes, decoder.counters


@pytest.mark.parametrize("field", ["f6=inf", "f6=nan", "f6=-3", "f6=1e9"])
def test_an_impossible_satellite_count_is_counted_and_read_as_zero(field):
    key, value = field.split("=")
    (fix,), c = one_fix(sentence("GGA", **{key: value}))
    assert fix.satellites == 0 and c["bad_fields"] == 1 and c["fixes"] == 1


@pytest.mark.parametrize("vtg", [{"f0": "inf"}, {"f0": "nan"}, {"f0": "400"}, {"f6": "nan"}, {"f6": "-1"},
                                 {"f6": "1e9"}, {"f6": "inf"}])
def test_an_impossible_speed_or_course_is_counted_and_gives_no_velocity(vtg):
    (fix,), c = one_fix(sentence("GGA"), sentence("VTG", **vtg))
    assert fix.velocity is None and c["bad_fields"] == 1



@pytest.mark.parametrize("gga", [
    {"f1": "9500.000"}, {"f1": "9000.0001"}, {"f1": "4861.5"}, {"f2": "X"}, {"f2": ""}, {"f2": "NS"},
    {"f3": "20000.000"}, {"f3": "18100.0001"}, {"f3": "01160.0"}, {"f4": "Q"}, {"f4": "e"},
    {"f8": "nan"}, {"f8": "inf"}, {"f8": "1e9"}, {"f8": "-5000"}, {"f10": "nan"}, {"f10": "-inf"}, {"f10": "1e9"},
])
def test_a_position_that_cannot_be_is_counted_never_emitted(gga):
    fixes, c = one_fix(sentence("GGA", **gga))
    assert fixes == [] and c["implausible_fixes"] == 1


def test_pole_and_antimeridian_are_positions():
    (fix,), _ = one_fix(sentence("GGA", f1="9000.000", f2="S", f3="18000.000", f4="W"))
    np.testing.assert_allclose(fix.lla[:2], [-math.pi / 2, -math.pi])


@pytest.mark.parametrize("hhmmss", ["256161", "240000", "236000", "235961", "123456e9", "12345", "12:34:56",
                                    "1234567", "-12345", " 12345", "nan"])
def test_a_time_that_is_not_a_time_of_day_is_refused(hhmmss):
    assert seconds_of_day(hhmmss) is None
    fixes, c = one_fix(sentence("GGA", hhmmss))
    assert fixes == [] and c["invalid_fixes"] == 1


def test_times_of_day_parse_exactly():
    assert seconds_of_day("235960.50") == 86400.5  # a leap second
    assert seconds_of_day("000000") == 0.0 and seconds_of_day("123519.") == 45319.0



@pytest.mark.parametrize("gst", [{"f5": "-0.5"}, {"f6": "nan"}, {"f7": "inf"}, {"f5": "1e9"}, {"f6": "-inf"}])
def test_an_impossible_gst_sigma_is_counted_and_hdop_used_instead(gst):
    (fix,), c = one_fix(sentence("GGA", f7="2.0"), sentence("GST", **gst))
    h, v = GnssDecoderConfig().sigma_rtk_fixed_m
    np.testing.assert_allclose(fix.sigma, [2.0 * h, 2.0 * h, 2.0 * v])
    assert c["bad_fields"] == 1


@pytest.mark.parametrize("hdop", ["0", "-1", "nan", "inf", "1e300"])
def test_an_impossible_hdop_is_counted_and_the_nominal_sigma_used(hdop):
    (fix,), c = one_fix(sentence("GGA", f7=hdop))
    h, v = GnssDecoderConfig().sigma_rtk_fixed_m
    np.testing.assert_allclose(fix.sigma, [h, h, v])
    assert c["bad_fields"] == 1


def test_an_impossible_pubx_accuracy_falls_back_to_hdop():
    (fix,), c = one_fix(sentence("GGA", f7="2.0"), sentence("PUBX", f8="nan", f9="3"))
    assert fix.sigma[0] == pytest.approx(2.0 * GnssDecoderConfig().sigma_rtk_fixed_m[0]) and c["bad_fields"] == 1



@pytest.mark.parametrize("date", ["320219", "290223", "000000", "311399", "31022a", "1x1170"])
def test_an_rmc_date_that_is_no_date_is_counted_and_the_last_date_kept(date):
    decoder = GnssDecoder()
    stream = sentence("GGA", "120000.00") + sentence("RMC", "120000.00", f8="010124")
    stream += sentence("GGA", "120001.00") + sentence("RMC", "120001.00", f8=date) + sentence("GST", "120002.00")
    first, second = decoder.decode(0.0, stream)
    assert second.utc_time - first.utc_time == 1.0 and decoder.counters["bad_fields"] == 1
    assert dt.datetime.fromtimestamp(second.utc_time, dt.timezone.utc).date() == dt.date(2024, 1, 1)


def test_midnight_rollovers_without_a_date_stop_at_the_last_date():
    decoder = GnssDecoder()
    decoder.decode(0.0, sentence("GGA", "235959.00") + sentence("RMC", "235959.00", f8="311268")
                   + sentence("GST", "000000.00"))
    decoder._date = dt.date.max  # as after 2.9 million rollovers with no RMC date
    (fix,) = decoder.decode(1.0, sentence("GGA", "000000.50") + sentence("GST", "000001.00"))
    assert fix.utc_time == (dt.date.max - dt.date(1970, 1, 1)).days * 86400.0 + 0.5



@pytest.mark.parametrize("sent, flipped", [
    # Real sentences (Trimble, F9P) and the one flip ('.' -> '*') that leaves a prefix
    # with a matching checksum.
    ("$GPGGA,132829.30,4134.49937028,N,09345.03477333,W,2,09,1.0,279.525,M,-31.442,M,14.2,0133*49", "279*525"),
    ("$GPRMC,132822.40,A,4134.49882154,N,09345.03335769,W,2.173,319.642,180320,11.5985,E,D*23", "W,2*173"),
    ("$GPRMC,132826.30,A,4134.49954287,N,09345.03481928,W,0.511,334.110,180320,11.5985,E,D*29", "334*110"),
    ("$GPGGA,132820.70,4134.49822493,N,09345.03347183,W,2,09,1.0,277.995,M,-31.442,M,7.6,0133*77", "132820*70"),
    ("$GNGGA,004001.00,4552.65403,S,17030.00677,E,1,12,0.66,14.2,M,1.8,M,,*56", "4552*65"),
])
def test_a_sentence_cut_short_by_a_flip_never_becomes_part_of_a_fix(sent, flipped):
    head, tail = flipped.split("*")
    cut = sent.index(f"{head}.{tail}") + len(head)
    corrupted = (sent[:cut] + "*" + sent[cut + 1 :]).encode() + b"\r\n"
    assert NmeaFramer().feed(corrupted) == [sent[:cut] + "*" + tail[:2]]
    good = sentence("GGA", sent.split(",")[1]) if "RMC" in sent else b""
    fixes, c = one_fix(good, corrupted)
    assert all(f.velocity is None and f.lla[2] == pytest.approx(1.8) for f in fixes)
    assert c["invalid_fixes" if "GGA" in sent else "parse_errors"] == 1



JUMP_CHECKED = GnssDecoderConfig(max_speed_mps=100.0)


def track(offsets_deg: list[float], dt_s: float = 0.1) -> tuple[list, dict[str, int]]:
    """Fixes of a stationary receiver whose latitude is off by ``offsets_deg[k]`` at epoch k
    (jump check at 100 m/s)."""
    decoder = GnssDecoder(JUMP_CHECKED)
    stream = b""
    for k, off in enumerate(offsets_deg):
        t = 43200.0 + k * dt_s
        hhmmss = f"{int(t // 3600):02d}{int(t % 3600 // 60):02d}{t % 60:05.2f}"
        deg = 48.0 + off
        stream += sentence("GGA", hhmmss, f1=f"{int(deg):02d}{(deg % 1) * 60:011.8f}")
    fixes = decoder.decode(0.0, stream + sentence("GST", "235959.00"))
    return [round(math.degrees(f.lla[0]) - 48.0, 6) for f in fixes], decoder.counters


def test_an_impossible_jump_is_counted_and_costs_only_itself():
    lats, c = track([0.0, 0.0, 1.0, 0.0, 0.0])  # 111 km in 0.1 s
    assert lats == [0.0, 0.0, 0.0, 0.0] and c["jumps"] == 1


def test_a_relocation_is_believed_from_its_second_fix():
    lats, c = track([0.0, 0.0, 1.0, 1.0, 1.0])
    assert lats == [0.0, 0.0, 1.0, 1.0] and c["jumps"] == 1


def test_glitches_within_reach_and_moves_after_an_outage_are_passed_on():
    lats, c = track([0.0, 0.00005, 0.0], dt_s=0.1)  # 5.6 m: the estimator's gate decides
    assert lats == [0.0, 0.00005, 0.0] and c["jumps"] == 0
    lats, c = track([0.0, 0.09], dt_s=100.0)  # 10 km in 100 s: reachable at 100 m/s
    assert lats == [0.0, 0.09] and c["jumps"] == 0


def test_without_max_speed_positions_are_not_judged():
    decoder = GnssDecoder()
    stream = sentence("GGA", "120000.00") + sentence("GGA", "120000.10", f1="5807.038") + sentence("GST", "120001.00")
    assert len(decoder.decode(0.0, stream)) == 2 and decoder.counters["jumps"] == 0



# --- GNSS decoder: properties over generated streams and corrupted captures ----------------

CONFIGS = (GnssDecoderConfig(), JUMP_CHECKED, GnssDecoderConfig(min_fix_quality=4, sigma_floor_m=0.0))


def decoder_case(seed: int, n: int, p_wrong: float, pieces: list[tuple[str, int]], config: GnssDecoderConfig,
                 chunk: int) -> Counter:
    """``n`` epochs whose fields are wrong with probability ``p_wrong`` (NaN, inf, absurd,
    malformed, cut short, extra fields), garbage pieces between sentences, ``chunk``-byte
    reads: only sane fixes; with nothing wrong, a fix for every epoch but perhaps the last
    (which waits for a next epoch when it lacks a sentence the previous one had)."""
    rng = random.Random(seed)
    epochs = fix_epochs(rng, n, p_wrong)
    ends = [0] + [m.end() for m in re.finditer(rb"\r\n", epochs)]
    stream, at = b"", 0
    for kind, s in pieces:
        if kind != "valid":
            cut = rng.choice(ends[ends.index(at):])
            stream += epochs[at:cut] + piece(kind, s)
            at = cut
    stream += epochs[at:]
    fixes, decoder = decode_checked(stream, config, chunk)
    stats = decoder_stats(decoder) + Counter(bytes=len(stream))
    if p_wrong == 0.0:
        assert len(fixes) >= n - 1
        stats += Counter(expected=n - 1, recovered=min(len(fixes), n - 1))
    return stats


@functools.lru_cache(maxsize=None)
def clean_fixes(name: str) -> tuple[tuple[tuple[int, int], ...], dict[int, tuple]]:
    """Sentence spans of a clean capture and, per GGA (by sentence index), its fix's lla."""
    data = capture(name)
    spans = tuple(sentence_spans(data))
    gga = [k for k, (a, _) in enumerate(spans) if data[a + 3 : a + 6] == b"GGA"]
    clean = GnssDecoder().decode(0.0, data)
    assert len(clean) == len(gga)
    return spans, {k: tuple(f.lla) for k, f in zip(gga, clean)}


def capture_decoder_case(name: str, seed: int, mode: str, n: int, chunk: int) -> Counter:
    """A corrupted real capture through the decoder: only sane fixes, the fix of every
    GGA no corruption landed in (but the last epoch's, which waits for a next epoch), and
    with single flips no position that was not in the capture."""
    data = capture(name)
    spans, lla_of = clean_fixes(name)
    corrupted, touched = corrupt(data, list(spans), random.Random(seed), mode, n)
    fixes, decoder = decode_checked(corrupted, GnssDecoderConfig(), chunk)
    got = {tuple(f.lla) for f in fixes}
    wanted = [lla_of[k] for k in sorted(lla_of)[:-1] if k not in touched]
    assert all(lla in got for lla in wanted)
    if mode == "flip":
        assert got <= set(lla_of.values())
    return decoder_stats(decoder) + Counter(bytes=len(corrupted), expected=len(wanted),
                                            recovered=sum(lla in got for lla in wanted))


@fast(150)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30), p_wrong=st.sampled_from((0.0, 0.05, 0.3, 1.0)),
       pieces=PIECES, config=st.sampled_from(CONFIGS), chunk=st.sampled_from((1, 17, 4096)))
def test_decoder_never_raises_and_emits_only_sane_fixes(seed, n, p_wrong, pieces, config, chunk):
    decoder_case(seed, n, p_wrong, pieces, config, chunk)


@pytest.mark.parametrize("name", CAPTURES[:3])
@fast(10)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(CORRUPTIONS + ("mixed",)), n=st.integers(1, 60),
       chunk=st.sampled_from((1, 100, 4096)))
def test_corrupted_captures_still_give_every_fix_whose_gga_was_not_touched(name, seed, mode, n, chunk):
    capture_decoder_case(name, seed, mode, n, chunk)
