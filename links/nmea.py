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
from functools import reduce

import numpy as np

from estimator.measurements import FixQuality

KNOTS_PER_MPS = 3600.0 / 1852.0
"""Speed conversion: 1 knot = 1852 m/h."""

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
