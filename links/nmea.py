"""NMEA 0183: sentence framing in a mixed byte stream, GNSS decoding, and encoding for the
simulator.

Encoding (``encode_gnss_epoch``) writes one receiver epoch as GGA, RMC, VTG and GST lines
the way a high-precision receiver does: latitude/longitude with 8 decimals of minutes
(1.9e-5 m), altitude with 0.1 mm, a geoid separation of 0 so that the GGA altitude *is*
the ellipsoidal height, UTC with 10 ms resolution (rates up to 50 Hz), speed and course
with 4 decimals. Decoding one such epoch gives the position back to well under a
millimetre and the fix quality, σ and velocity exactly (to the written decimals).
"""
from __future__ import annotations

import datetime as _dt
import math
import re
from dataclasses import dataclass, field
from functools import reduce

import numpy as np
import pynmea2

from estimator.geodesy import LocalFrame, geodetic_to_ecef
from estimator.measurements import FixQuality, GnssFix

from .clockmap import ClockMap, ClockMapConfig

KNOTS_PER_MPS = 3600.0 / 1852.0
"""Speed conversion: 1 knot = 1852 m/h."""

HEIGHT_RANGE_M = (-1000.0, 50_000.0)
"""Ellipsoidal heights a fix may have (m): below the Dead Sea shore (-430 m) over the
deepest geoid low (-106 m) with margin, up to the u-blox airborne limit of 50 km."""

MAX_SIGMA_M = 1e6
"""Largest 1-σ position accuracy taken as a number (m): beyond it (or negative, NaN) a GST,
``PUBX,00`` or HDOP field is corrupted."""

MAX_SPEED_MPS = 515.0
"""1000 knots, the fastest ground speed taken as real (receivers stop reporting above it
under the COCOM limits): a faster one is a corrupted field."""

JUMP_MARGIN_M = 1000.0
"""Distance beyond ``max_speed_mps`` × the time between two fixes at which the second is
an impossible jump: larger than any solution error a receiver reports as a fix (a
single-point fix in a street canyon is off by tens of metres), smaller than the error of
a corrupted degree or minute digit (1′ of latitude is 1.85 km). Smaller glitches are the
estimator's innovation gate's to reject."""

NOMINAL_SIGMA_M: dict[FixQuality, tuple[float, float]] = {
    FixQuality.SINGLE: (2.5, 5.0),
    FixQuality.DGPS: (0.7, 1.4),
    FixQuality.PPS: (2.5, 5.0),
    FixQuality.RTK_FIXED: (0.015, 0.03),
    FixQuality.RTK_FLOAT: (0.3, 0.6),
    FixQuality.DEAD_RECKONING: (5.0, 10.0),
}
"""1-σ (horizontal per axis, vertical) in metres of each solution type at HDOP 1 (the range
error the solution type achieves). σ = HDOP × nominal is what a receiver without GST is
taken to mean; the encoder writes HDOP = σ_h / nominal so both directions agree."""

POS_MODE = {
    FixQuality.INVALID: "N",
    FixQuality.SINGLE: "A",
    FixQuality.DGPS: "D",
    FixQuality.PPS: "P",
    FixQuality.RTK_FIXED: "R",
    FixQuality.RTK_FLOAT: "F",
    FixQuality.DEAD_RECKONING: "E",
}
"""NMEA 4.10 RMC/VTG posMode letter for each GGA fix quality."""

_UNIX_EPOCH = _dt.date(1970, 1, 1)


def nmea_checksum(body: str) -> str:
    """XOR of the characters between ``$`` and ``*``, as two upper-case hex digits."""
    return f"{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def encode_sentence(body: str) -> bytes:
    """``$body*CS\\r\\n`` in ASCII; ``body`` is the address field and data, e.g. ``GNGGA,...``."""
    return f"${body}*{nmea_checksum(body)}\r\n".encode("ascii")


def _angle_dm(value_deg: float, degree_digits: int) -> str:
    """``d..dmm.mmmmmmmm`` of ``|value_deg|``, rounded in integer units of 1e-8 minute so
    that rounding can never produce 60 minutes."""
    n = round(abs(value_deg) * 60.0 * 1e8)
    degrees, rem = divmod(n, 60 * 10**8)
    minutes, frac = divmod(rem, 10**8)
    return f"{degrees:0{degree_digits}d}{minutes:02d}.{frac:08d}"


def _utc_fields(utc_s: float) -> tuple[str, str]:
    """(``hhmmss.ss``, ``ddmmyy``) of UNIX seconds, rounded to 10 ms."""
    centis = round(utc_s * 100.0)
    days, tod = divmod(centis, 8_640_000)
    hours, rem = divmod(tod, 360_000)
    minutes, rem = divmod(rem, 6_000)
    seconds, cs = divmod(rem, 100)
    date = _UNIX_EPOCH + _dt.timedelta(days=days)
    return f"{hours:02d}{minutes:02d}{seconds:02d}.{cs:02d}", date.strftime("%d%m%y")


def encode_gnss_epoch(
    utc_s: float,
    lla: np.ndarray,
    fix_quality: int,
    satellites: int,
    sigma_enu: np.ndarray,
    velocity_en: np.ndarray | None,
    talker: str = "GN",
) -> bytes:
    """One receiver epoch as ``GGA, RMC, VTG, GST`` lines.

    ``utc_s``: UNIX seconds (UTC) of the fix. ``lla``: ``[lat rad, lon rad, ellipsoidal
    height m]``. ``sigma_enu``: 1-σ (m) east, north, up, written to GST as σlon, σlat,
    σalt and to GGA as HDOP = rms(σE, σN) / nominal σ of the fix quality. ``velocity_en``:
    ENU ``[east, north]`` m/s → RMC/VTG speed and true course, or None for empty fields.
    """
    quality = FixQuality(int(fix_quality))
    lat_deg, lon_deg, height = math.degrees(float(lla[0])), math.degrees(float(lla[1])), float(lla[2])
    hms, ddmmyy = _utc_fields(utc_s)
    lat = f"{_angle_dm(lat_deg, 2)},{'N' if lat_deg >= 0.0 else 'S'}"
    lon = f"{_angle_dm(lon_deg, 3)},{'E' if lon_deg >= 0.0 else 'W'}"
    se, sn, su = (float(s) for s in sigma_enu)
    sigma_h = math.sqrt(0.5 * (se * se + sn * sn))
    hdop = min(sigma_h / NOMINAL_SIGMA_M[quality][0], 99.99) if quality != FixQuality.INVALID else 99.99
    mode = POS_MODE[quality]
    if velocity_en is None:
        knots = kmh = course = ""
    else:
        ve, vn = float(velocity_en[0]), float(velocity_en[1])
        speed = math.hypot(ve, vn)
        knots, kmh = f"{speed * KNOTS_PER_MPS:.4f}", f"{speed * 3.6:.4f}"
        course = f"{math.degrees(math.atan2(ve, vn)) % 360.0:.4f}"
    status = "V" if quality == FixQuality.INVALID else "A"
    rms = math.sqrt((se * se + sn * sn + su * su) / 3.0)
    major, minor, orient = (sn, se, 0.0) if sn >= se else (se, sn, 90.0)
    bodies = (
        f"{talker}GGA,{hms},{lat},{lon},{int(quality)},{int(satellites):02d},{hdop:.2f},{height:.4f},M,0.0,M,,",
        f"{talker}RMC,{hms},{status},{lat},{lon},{knots},{course},{ddmmyy},,,{mode},V",
        f"{talker}VTG,{course},T,,M,{knots},N,{kmh},K,{mode}",
        f"{talker}GST,{hms},{rms:.4f},{major:.4f},{minor:.4f},{orient:.1f},{sn:.4f},{se:.4f},{su:.4f}",
    )
    return b"".join(encode_sentence(b) for b in bodies)


_BODY_RUN = re.compile(rb"[\x20-\x23\x25-\x29\x2b-\x7e]*")
"""Characters allowed between ``$`` and ``*``: printable ASCII except ``$`` and ``*``."""
_HEX = frozenset(b"0123456789ABCDEFabcdef")
_ADDRESS = re.compile(r"[A-Z][A-Z0-9]{3,}")
"""An address field: talker + formatter (``GNGGA``) or ``P`` + maker (+ type: ``PUBX``,
``PMTK001``)."""


class NmeaFramer:
    """``$body*hh`` sentences out of an arbitrary byte stream.

    The stream may carry binary frames (UBX ``B5 62``, RTCM3 ``D3``), ``#`` comments and line
    noise between sentences: everything outside a sentence is dropped and counted in
    ``dropped_bytes`` (line ends excepted, so the count does not depend on where reads
    split). A sentence is the longest run of printable characters after ``$`` up to
    ``*`` and two hex digits; a run cut short by a non-printable byte or another ``$`` is
    dropped (``unterminated``; so are sentences without a checksum). Sentences whose body exceeds ``max_length`` characters are
    dropped (``too_long``): NMEA 0183 allows 82 but real receivers exceed it (u-blox
    ``PUBX,03`` is ~20 characters per tracked satellite), and the bound keeps the
    buffer small whatever arrives. The output is the same however the stream is chunked.

    A run whose checksum matches but whose address field (up to the first comma) is not
    an upper-case letter and three or more upper-case letters or digits is refused
    (``bad_address``): that is what a single bit flip turning a comma (or a ``4``) into
    ``$`` leaves behind, the tail of a sentence, and its checksum matches whenever the
    characters cut off XOR to zero (348 of the 1,014,264 single-bit flips of the real
    captures).

    Every byte fed is accounted for: ``fed = Σ len(sentence returned) + rejected_bytes +
    dropped_bytes + CR/LF bytes + buffered``, where ``rejected_bytes`` are the bytes of
    complete ``$…*hh`` runs refused for their checksum (``bad_checksum``) or address
    (``bad_address``) and CR/LF never belong to a sentence or to the buffer. Each ``$`` fed
    ends up counted exactly once: as a sentence, ``bad_checksum``, ``bad_address``,
    ``too_long``, ``unterminated`` or still buffered.
    """

    def __init__(self, max_length: int = 1024) -> None:
        self.max_length = max_length
        self._buf = bytearray()
        self.counters: dict[str, int] = {
            "sentences": 0, "bad_checksum": 0, "dropped_bytes": 0, "too_long": 0, "unterminated": 0,
            "bad_address": 0, "rejected_bytes": 0,
        }

    @property
    def buffered(self) -> int:
        """Bytes held back: the start of a sentence waiting for its end (at most
        ``max_length + 3``)."""
        return len(self._buf)

    def _drop(self, start: int, end: int) -> None:
        b = self._buf
        self.counters["dropped_bytes"] += end - start - b.count(b"\r", start, end) - b.count(b"\n", start, end)

    def feed(self, data: bytes) -> list[str]:
        """Valid sentences completed by ``data``, in order, as ``$body*HH`` text (checksum in
        upper case)."""
        buf = self._buf
        buf += data
        out: list[str] = []
        c = self.counters
        i = 0
        while True:
            s = buf.find(b"$", i)
            if s < 0:
                self._drop(i, len(buf))
                i = len(buf)
                break
            self._drop(i, s)
            j = _BODY_RUN.match(buf, s + 1).end()
            if j - s - 1 > self.max_length:
                c["too_long"] += 1
                self._drop(s, s + 1)
                i = s + 1
                continue
            digits = buf[j + 1 : j + 3]  # of the checksum, as far as they have arrived
            if j == len(buf) or (buf[j] == 0x2A and len(digits) < 2 and all(d in _HEX for d in digits)):
                i = s  # incomplete: wait for more bytes
                break
            if buf[j] != 0x2A or len(digits) < 2 or digits[0] not in _HEX or digits[1] not in _HEX:
                c["unterminated"] += 1
                self._drop(s, j)
                i = j
                continue
            body = buf[s + 1 : j].decode("ascii")
            checksum = nmea_checksum(body)
            if checksum != buf[j + 1 : j + 3].decode("ascii").upper():
                c["bad_checksum"] += 1
                c["rejected_bytes"] += j + 3 - s
            elif not _ADDRESS.fullmatch(body.split(",", 1)[0]):
                c["bad_address"] += 1
                c["rejected_bytes"] += j + 3 - s
            else:
                c["sentences"] += 1
                # Lower-case hex is accepted but written back in upper case: a bit flip
                # that changed only a checksum letter's case leaves the sentence intact.
                out.append(f"${body}*{checksum}")
            i = j + 3
        del buf[:i]
        return out


def sentence_type(sentence: str) -> str:
    """Type of a ``$...`` sentence without its talker: ``GGA`` for ``$GNGGA,...``; the
    whole address for proprietary sentences (``PUBX``, ``PCMAG``)."""
    address = sentence[1:].split(",", 1)[0].split("*", 1)[0]
    return address if address.startswith("P") else address[2:]


@dataclass(frozen=True)
class GnssDecoderConfig:
    """How NMEA from one receiver becomes ``GnssFix``es.

    ``latency_s``: arrival of the GGA minus the fix's time of validity (receiver
    computation + output queue + serial transfer); with ``time_source = "utc"`` the
    smallest such latency (see ``GnssDecoder``). ``origin_*``: a fixed local ENU origin
    (all three, degrees and ellipsoidal metres) or None for the first accepted fix.
    ``sigma_*_m``: (horizontal per axis, vertical) 1-σ of each solution type at HDOP 1,
    used as HDOP × nominal when an epoch has neither GST nor ``PUBX,00``.
    ``max_speed_mps``: the fastest the antenna can move; a fix farther than
    ``max_speed_mps`` × Δt + ``JUMP_MARGIN_M`` from the last one is an impossible jump,
    refused and counted (``jumps``). None: no such check, the estimator's gate alone
    judges positions.
    """

    latency_s: float = field(default=0.0, metadata={"range": (0.0, 2.0), "unit": "s"})
    origin_lat_deg: float | None = field(default=None, metadata={"range": (-90.0, 90.0), "unit": "deg"})
    origin_lon_deg: float | None = field(default=None, metadata={"range": (-180.0, 180.0), "unit": "deg"})
    origin_height_m: float | None = field(default=None, metadata={"range": (-1000.0, 20000.0), "unit": "m"})
    min_fix_quality: int = field(default=int(FixQuality.SINGLE), metadata={"range": (1, 6)})
    sigma_floor_m: float = field(default=0.005, metadata={"range": (0.0, 100.0), "unit": "m"})
    velocity_sigma_mps: float = field(default=0.1, metadata={"range": (0.001, 100.0), "unit": "m/s"})
    sigma_single_m: tuple[float, float] = field(
        default=NOMINAL_SIGMA_M[FixQuality.SINGLE], metadata={"range": (0.0, 1000.0), "unit": "m"})
    sigma_dgps_m: tuple[float, float] = field(
        default=NOMINAL_SIGMA_M[FixQuality.DGPS], metadata={"range": (0.0, 1000.0), "unit": "m"})
    sigma_pps_m: tuple[float, float] = field(
        default=NOMINAL_SIGMA_M[FixQuality.PPS], metadata={"range": (0.0, 1000.0), "unit": "m"})
    sigma_rtk_fixed_m: tuple[float, float] = field(
        default=NOMINAL_SIGMA_M[FixQuality.RTK_FIXED], metadata={"range": (0.0, 1000.0), "unit": "m"})
    sigma_rtk_float_m: tuple[float, float] = field(
        default=NOMINAL_SIGMA_M[FixQuality.RTK_FLOAT], metadata={"range": (0.0, 1000.0), "unit": "m"})
    sigma_dead_reckoning_m: tuple[float, float] = field(
        default=NOMINAL_SIGMA_M[FixQuality.DEAD_RECKONING], metadata={"range": (0.0, 1000.0), "unit": "m"})
    max_sentence_length: int = field(default=1024, metadata={"range": (82, 65536), "unit": "characters"})
    max_speed_mps: float | None = field(default=None, metadata={"range": (1.0, MAX_SPEED_MPS), "unit": "m/s"})
    time_source: str = field(default="utc", metadata={"choices": ("utc", "arrival")})
    # GNSS epochs come at 1-20 Hz: a longer window than the FC's holds enough of them.
    clock: ClockMapConfig = field(default_factory=lambda: ClockMapConfig(window_s=10.0))

    def __post_init__(self) -> None:
        origin = (self.origin_lat_deg, self.origin_lon_deg, self.origin_height_m)
        if any(v is None for v in origin) and any(v is not None for v in origin):
            raise ValueError("origin_lat_deg, origin_lon_deg and origin_height_m go together (all or none)")

    @property
    def origin(self) -> LocalFrame | None:
        if self.origin_lat_deg is None:
            return None
        return LocalFrame.from_degrees(self.origin_lat_deg, self.origin_lon_deg, self.origin_height_m)

    def nominal_sigma(self, quality: FixQuality) -> tuple[float, float]:
        return getattr(self, f"sigma_{quality.name.lower()}_m")


_FIX_TYPES = frozenset({"GGA", "RMC", "VTG", "GST", "PUBX"})
"""Sentence types that contribute to a fix (``PUBX`` means ``PUBX,00``)."""

_MIN_FIELDS = {"GGA": 12, "RMC": 10, "VTG": 8, "GST": 8, "PUBX": 12}
"""Fewest data fields (pynmea2's ``data``) a fix-contributing sentence must have: every
field the decoder reads and the one after it. A bit flip that turns a ``.`` into ``*``
before two hex digits cuts a sentence short, and the checksum of what is left matches one
time in 256 (7 of the 1,014,264 single-bit flips of the real captures; one left a Trimble
GGA without its geoid separation: 31 m of height). Cut inside a field the decoder reads,
such a sentence has too few fields. GST has no field after σ up, so a cut inside that
last field stays undetectable."""


_HHMMSS = re.compile(r"([0-9]{2})([0-9]{2})([0-9]{2}(?:\.[0-9]*)?)")
_ANGLE = re.compile(r"([0-9]+)([0-9]{2}\.[0-9]+)")


def seconds_of_day(hhmmss: str) -> float | None:
    """UTC seconds of day of ``hhmmss[.ss...]``, parsed exactly (pynmea2 truncates to µs
    through a float product); None when empty, malformed or not a time of day (hours ≥ 24,
    minutes ≥ 60, seconds ≥ 61: 60.x is a leap second)."""
    m = _HHMMSS.fullmatch(hhmmss)
    if m is None:
        return None
    hours, minutes, seconds = int(m[1]), int(m[2]), float(m[3])
    if hours >= 24 or minutes >= 60 or seconds >= 61.0:
        return None
    return hours * 3600 + minutes * 60 + seconds


def _degrees(dm: str, hemisphere: str, signs: str, limit: float) -> float | None:
    """Signed degrees of an NMEA ``d..dmm.mm…`` angle and its hemisphere letter (``signs``:
    the positive one and the negative one, ``"NS"``). ValueError when the text is not such
    an angle; None when it is one that cannot be: another letter, minutes ≥ 60 or more
    than ``limit`` degrees (pynmea2 reads all three as valid, an unknown letter as 0°)."""
    m = _ANGLE.fullmatch(dm)
    if m is None:
        raise ValueError(f"not an NMEA angle: {dm!r}")
    minutes = float(m[2])
    value = int(m[1]) + minutes / 60.0
    if len(hemisphere) != 1 or hemisphere not in signs or minutes >= 60.0 or value > limit:
        return None
    return -value if hemisphere == signs[1] else value


def _field(msg: pynmea2.NMEASentence, index: int) -> str:
    """Raw text of data field ``index`` ('' when the sentence is shorter)."""
    return msg.data[index] if index < len(msg.data) else ""


def _checked_sigma(e: float, n: float, u: float) -> tuple[tuple[float, float, float], bool]:
    """(σ ENU, whether each is in [0, ``MAX_SIGMA_M``]: not negative, NaN or absurd)."""
    return (e, n, u), all(0.0 <= x <= MAX_SIGMA_M for x in (e, n, u))


def _number(text: str) -> float | None:
    try:
        return float(text) if text else None
    except ValueError:
        return None


@dataclass
class _Epoch:
    """The fix-contributing sentences of one receiver epoch (one UTC time)."""

    tod: float
    sentences: dict[str, pynmea2.NMEASentence] = field(default_factory=dict)
    t: float | None = None  # arrival of the GGA
    emitted: bool = False


class GnssDecoder:
    """NMEA bytes → one ``GnssFix`` per receiver epoch (``Decoder`` protocol).

    Talker-agnostic (GP/GN/GL/GA/GB...). An epoch is the set of GGA, RMC, GST and
    ``PUBX,00`` with one UTC time, plus the VTG (which has no time) that arrives while the
    epoch is open.

    Time of validity ``t``: the receiver stamps each epoch with its UTC time, which is
    exact; its arrival here is late by a latency that varies (output queue, USB/serial, the
    reader thread waiting for the interpreter while the control loop solves). So with
    ``time_source = "utc"`` the UTC time is mapped onto the process clock by the lower
    envelope of (arrival − UTC) over a window (``ClockMap``: offset + the smallest latency
    seen) and ``latency_s`` — that smallest latency — is subtracted: the jitter drops out.
    Before the RMC gives a date, and with ``"arrival"``, ``t`` = the GGA's arrival −
    ``latency_s``.

    When to emit: receivers send an epoch as a burst (u-blox: RMC, VTG, GGA, GSA, GSV, GLL,
    GST, ZDA; Trimble: GGA, RMC; the simulator: GGA, RMC, VTG, GST), so GST and RMC may
    follow the GGA. The decoder learns which fix types the receiver sends per epoch (the set
    seen in the previous epoch) and emits the epoch as soon as its GGA and all of those are
    in: still inside the same burst — measured over the real captures, 1.75 kB after the GGA
    for the F9P and 1.4 kB for the F9R (the GSA/GSV/GLL lines before GST: 0.15 / 0.12 s at
    115200 Bd, against 1 s for the next epoch; turn GSV off to shorten it), 89 B (the RMC)
    for the Trimble, nothing for GGA-only receivers. Emitting at the GGA with the previous
    epoch's GST would save that but pair a fix with another epoch's σ and miss a velocity
    sent after the GGA (Trimble). The first epoch, and any epoch that
    misses an expected sentence, is emitted when the next epoch's first timed sentence
    arrives. A fix-contributing sentence arriving after its epoch was emitted is counted
    (``late_sentences``) and teaches the set for the next epoch.

    σ: GST (E from σlon, N from σlat, U from σalt), else ``PUBX,00`` hAcc/√2, hAcc/√2, vAcc,
    else HDOP × the configured nominal σ of the fix quality; never below ``sigma_floor_m``.
    Height = GGA MSL altitude + geoid separation. Velocity: VTG km/h + true course, else RMC
    knots + course; (0, 0) with σ = max(``velocity_sigma_mps``, speed) when the course
    is empty (receivers drop it below a speed threshold); None without a speed.
    ``utc_time``: UNIX seconds from the RMC date (the last RMC date, rolled over at
    midnight, when this epoch has none), None before any date.

    Counters (plus the framer's): ``fixes``, ``invalid_fixes`` (quality 0/unknown or no
    position), ``below_min_quality``, ``parse_errors``, ``ignored`` (types that do not
    make fixes: GSA, GSV, ZDA, other proprietary ...), ``late_sentences``,
    ``epochs_without_gga``, ``implausible_fixes`` (a GGA whose position cannot be:
    latitude beyond ±90°, longitude beyond ±181°, minutes ≥ 60, a hemisphere letter other
    than N/S or E/W, a height that is not finite or outside ``HEIGHT_RANGE_M``), ``jumps``
    (with ``max_speed_mps``: a position that moved impossibly fast, see ``_jumped``),
    ``bad_fields`` (a field that parses but cannot be true — a satellite count outside
    0..999, a GST/``PUBX,00`` σ that is negative, NaN or above ``MAX_SIGMA_M``, an HDOP
    that is not positive, a speed that is negative, NaN or above ``MAX_SPEED_MPS``, a
    course outside 0-360°, an RMC date that is no date (32 Feb) — is taken as absent: 0
    satellites, σ from the next source, no velocity, the last date).
    """

    def __init__(self, config: GnssDecoderConfig | None = None) -> None:
        self.config = config or GnssDecoderConfig()
        self.framer = NmeaFramer(self.config.max_sentence_length)
        # The local ENU origin: the configured one, else that of the first accepted fix.
        self.frame: LocalFrame | None = self.config.origin
        self._own = {k: 0 for k in (
            "fixes", "invalid_fixes", "below_min_quality", "parse_errors", "ignored", "late_sentences",
            "epochs_without_gga", "implausible_fixes", "jumps", "bad_fields",
        )}
        self._epoch: _Epoch | None = None
        self.clock = ClockMap(self.config.clock)
        self._expected: frozenset[str] | None = None
        self._seen: set[str] = set()
        self._date: _dt.date | None = None
        self._last_tod = 0.0
        # (ECEF position, UTC time of day) of the last emitted fix and of the last one
        # refused as an impossible jump from it.
        self._last: tuple[np.ndarray, float] | None = None
        self._refused: tuple[np.ndarray, float] | None = None

    @property
    def counters(self) -> dict[str, int]:
        return {**self.framer.counters, **self._own}

    def decode(self, t: float, data: bytes) -> list[GnssFix]:
        out: list[GnssFix] = []
        for line in self.framer.feed(data):
            kind = sentence_type(line)
            if kind not in _FIX_TYPES:
                self._own["ignored"] += 1
                continue
            try:
                msg = pynmea2.parse(line[1:-3])
            except (ValueError, IndexError):  # pynmea2.ParseError; IndexError: PUBX without an id
                self._own["parse_errors"] += 1
                continue
            if kind == "PUBX" and _field(msg, 1) != "00":
                self._own["ignored"] += 1
                continue
            if len(msg.data) < _MIN_FIELDS[kind]:
                self._own["invalid_fixes" if kind == "GGA" else "parse_errors"] += 1
                continue
            self._add(t, kind, msg, out)
        return out

    def flush(self) -> list[GnssFix]:
        """The stream ended (end of a capture file): the open epoch, if it has its GGA and
        was waiting for sentences that will not come (the first epoch, or one that missed
        an expected sentence, is otherwise emitted only when the next epoch begins)."""
        out: list[GnssFix] = []
        self._close(out)
        self._epoch = None
        return out

    def _add(self, t: float, kind: str, msg: pynmea2.NMEASentence, out: list[GnssFix]) -> None:
        epoch = self._epoch
        if kind != "VTG":
            tod = seconds_of_day(_field(msg, 2 if kind == "PUBX" else 0))
            if tod is None:
                self._own["invalid_fixes" if kind == "GGA" else "parse_errors"] += 1
                return
            if epoch is None or round(tod, 3) != round(epoch.tod, 3):
                self._close(out)
                epoch = self._epoch = _Epoch(tod)
        if epoch is None:
            self._own["ignored"] += 1  # a VTG before any timed sentence has no epoch
            return
        self._seen.add(kind)
        if epoch.emitted:
            self._own["late_sentences"] += 1
            return
        epoch.sentences[kind] = msg
        if kind == "GGA":
            epoch.t = t
        if "GGA" in epoch.sentences and self._expected is not None and self._expected <= epoch.sentences.keys():
            self._emit(epoch, out)

    def _close(self, out: list[GnssFix]) -> None:
        """The open epoch ends (a new UTC time arrived): emit it if still pending."""
        epoch = self._epoch
        if epoch is None:
            return
        if not epoch.emitted:
            if "GGA" in epoch.sentences:
                self._emit(epoch, out)
            else:
                self._own["epochs_without_gga"] += 1
        self._expected = frozenset(self._seen)
        self._seen = set()

    def _emit(self, epoch: _Epoch, out: list[GnssFix]) -> None:
        epoch.emitted = True
        fix = self._fix(epoch)
        if fix is not None:
            self._own["fixes"] += 1
            out.append(fix)

    def _fix(self, epoch: _Epoch) -> GnssFix | None:
        c = self.config
        s = epoch.sentences
        gga = s["GGA"]
        rmc = s.get("RMC")
        date = None if rmc is None else rmc.datestamp  # pynmea2: a date, None, or text it cannot read
        if isinstance(date, str):
            self._own["bad_fields"] += 1
            date = None
        if date is not None:
            self._date = date
        elif self._date is not None and epoch.tod < self._last_tod - 43200.0 and self._date < _dt.date.max:
            self._date += _dt.timedelta(days=1)
        self._last_tod = epoch.tod
        try:
            quality = FixQuality(int(_field(gga, 5)))
        except ValueError:  # empty, or a code outside the table (7 manual, 8 simulator)
            quality = FixQuality.INVALID
        altitude = _number(_field(gga, 8))
        if quality == FixQuality.INVALID or not gga.lat or not gga.lon or altitude is None:
            self._own["invalid_fixes"] += 1
            return None
        if quality < c.min_fix_quality:
            self._own["below_min_quality"] += 1
            return None
        try:
            lat = _degrees(_field(gga, 1), _field(gga, 2), "NS", 90.0)
            # Up to 181°: an antimeridian crossing written without wrapping (180°00.03′W,
            # as the simulator's encoder does) is the same meridian as 179°59.97′E.
            lon = _degrees(_field(gga, 3), _field(gga, 4), "EW", 181.0)
        except ValueError:
            self._own["parse_errors"] += 1
            return None
        height = altitude + (_number(_field(gga, 10)) or 0.0)
        if lat is None or lon is None or not HEIGHT_RANGE_M[0] <= height <= HEIGHT_RANGE_M[1]:
            self._own["implausible_fixes"] += 1
            return None
        lla = np.array([math.radians(lat), math.radians(lon), height])
        if c.max_speed_mps is not None and self._jumped(lla, epoch.tod, c.max_speed_mps):
            self._own["jumps"] += 1
            return None
        if self.frame is None:
            self.frame = LocalFrame(float(lla[0]), float(lla[1]), float(lla[2]))
        velocity, velocity_sigma = self._velocity(s)
        utc = None if self._date is None else (self._date - _UNIX_EPOCH).days * 86400.0 + epoch.tod
        t = epoch.t if utc is None or c.time_source == "arrival" else self.clock.update(epoch.t, utc)
        return GnssFix(
            t=t - c.latency_s,
            position=self.frame.to_enu(lla),
            sigma=np.maximum(self._sigma(s, quality), c.sigma_floor_m),
            fix_quality=quality,
            velocity=velocity,
            velocity_sigma=velocity_sigma,
            lla=lla,
            satellites=self._satellites(gga),
            utc_time=utc,
        )

    def _sigma(self, s: dict[str, pynmea2.NMEASentence], quality: FixQuality) -> np.ndarray:
        """1-σ ENU (3,) m from the first source the epoch has whose values can be true (σ in
        [0, ``MAX_SIGMA_M``], HDOP > 0); a source with values that cannot is counted
        (``bad_fields``) and the next one used, down to HDOP 1."""
        h, v = self.config.nominal_sigma(quality)
        sources: list[tuple[tuple[float, float, float], bool]] = []  # (σ, can be true)
        gst = s.get("GST")
        if gst is not None:
            lat_s, lon_s, alt_s = (_number(_field(gst, i)) for i in (5, 6, 7))
            if None not in (lat_s, lon_s, alt_s):
                sources.append(_checked_sigma(lon_s, lat_s, alt_s))
        pubx = s.get("PUBX")
        if pubx is not None:
            h_acc, v_acc = _number(pubx.h_acc), _number(pubx.v_acc)
            if h_acc is not None and v_acc is not None:
                sources.append(_checked_sigma(h_acc / math.sqrt(2.0), h_acc / math.sqrt(2.0), v_acc))
        hdop = _number(_field(s["GGA"], 7))
        if hdop is not None:
            sigma, ok = _checked_sigma(hdop * h, hdop * h, hdop * v)
            sources.append((sigma, ok and hdop > 0.0))  # HDOP 0 would claim the floor σ
        for sigma, ok in sources:
            if ok:
                return np.array(sigma)
            self._own["bad_fields"] += 1
        return np.array([h, h, v])

    def _jumped(self, lla: np.ndarray, tod: float, max_speed: float) -> bool:
        """True if ``lla`` is out of reach (``max_speed`` × Δt + ``JUMP_MARGIN_M``, Δt from
        the UTC times of day) of the last emitted fix and of the last refused one.
        Two fixes in a row that agree with each other are believed, so one corrupted fix
        costs only itself and a real relocation one fix (never a lock-out)."""
        ecef = geodetic_to_ecef(lla)

        def reachable(ref: tuple[np.ndarray, float] | None) -> bool:
            if ref is None:
                return False
            dt = (tod - ref[1]) % 86400.0
            return float(np.linalg.norm(ecef - ref[0])) <= max_speed * dt + JUMP_MARGIN_M

        if self._last is None or reachable(self._last) or reachable(self._refused):
            self._last, self._refused = (ecef, tod), None
            return False
        self._refused = (ecef, tod)
        return True

    def _satellites(self, gga: pynmea2.NMEASentence) -> int:
        n = _number(_field(gga, 6))
        if n is not None and not 0.0 <= n < 1000.0:
            self._own["bad_fields"] += 1
            return 0
        return int(n or 0)

    def _velocity(self, s: dict[str, pynmea2.NMEASentence]) -> tuple[np.ndarray | None, float]:
        """(ENU [east, north] m/s or None, its 1-σ per axis)."""
        sigma = self.config.velocity_sigma_mps
        speed = course = None
        vtg, rmc = s.get("VTG"), s.get("RMC")
        if vtg is not None:
            kmh, course = _number(_field(vtg, 6)), _number(_field(vtg, 0))
            speed = None if kmh is None else kmh / 3.6
        if (speed is None or course is None) and rmc is not None:
            knots, course = _number(_field(rmc, 6)), _number(_field(rmc, 7))
            speed = None if knots is None else knots / KNOTS_PER_MPS
        if speed is None:
            return None, sigma
        if not 0.0 <= speed <= MAX_SPEED_MPS or (course is not None and not 0.0 <= course <= 360.0):
            self._own["bad_fields"] += 1
            return None, sigma
        if course is None:
            # Receivers drop the course below their speed threshold: standing still, to
            # within the reported speed.
            return np.zeros(2), max(sigma, speed)
        c = math.radians(course)
        return np.array([speed * math.sin(c), speed * math.cos(c)]), sigma
