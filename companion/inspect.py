"""``companion inspect PATH``: what a capture contains.

``inspect_path`` sniffs the format from the file's first bytes and dispatches through
``INSPECTORS`` (format name → function of the path returning the summary dict). A format
that is recognised but has no inspector registered is reported as unsupported rather than
guessed at. Recordings (``mcap``) are summarised by ``companion.recording``.

Every summary carries the DESIGN.md keys — ``format``, ``nmea_sentences`` (valid ones),
``nmea_bad_checksum``, ``nmea_types`` (``{"GGA": n}``, talker stripped),
``gga_fix_quality`` (``{"4": n}``), ``mavlink_messages`` (``{"HEARTBEAT": n}``, BAD_DATA
excluded), ``mavlink_bad_data`` — zero/empty for the other family, plus format-specific
rates and gaps.
"""
from __future__ import annotations

import struct
from collections import Counter
from pathlib import Path
from typing import Callable

import numpy as np

from links.nmea import GnssDecoder, NmeaFramer, seconds_of_day, sentence_type

from .recording import RawRecord, inspect_recording, read_recording

GNSS_LINK = "gnss"
"""The service's name of the GNSS link in a recording (``/raw/gnss``)."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
_TLOG_YEARS_US = (946684800 * 10**6, 4102444800 * 10**6)
"""A tlog record starts with a big-endian µs UNIX time; 2000..2100 is plausible."""
_MAVLINK_MAGIC = (0xFE, 0xFD)
_SNIFF_BYTES = 65536


def detect_format(head: bytes) -> str:
    """``mcap``, ``tlog``, ``nmea`` (text or mixed with binary) or ``unknown`` from the
    first bytes of a file."""
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if len(head) >= 9 and head[8] in _MAVLINK_MAGIC:
        (stamp,) = struct.unpack(">Q", head[:8])
        if _TLOG_YEARS_US[0] <= stamp < _TLOG_YEARS_US[1]:
            return "tlog"
    return "nmea" if NmeaFramer().feed(head) else "unknown"


def _empty() -> dict:
    return {
        "nmea_sentences": 0, "nmea_bad_checksum": 0, "nmea_types": {}, "gga_fix_quality": {},
        "mavlink_messages": {}, "mavlink_bad_data": 0,
    }


def _gaps(times: list[float]) -> tuple[float, float, float]:
    """(duration s, mean rate Hz, largest gap s) of increasing times."""
    if len(times) < 2:
        return 0.0, 0.0, 0.0
    d = np.diff(times)
    duration = float(times[-1] - times[0])
    return duration, (len(times) - 1) / duration if duration > 0 else 0.0, float(d.max())


def inspect_nmea(path: Path) -> dict:
    """NMEA text or a mixed NMEA/UBX/RTCM3 stream.

    Extra keys: ``bytes``, ``nmea_talkers``, ``nmea_dropped_bytes`` (binary frames and
    comments included), ``nmea_too_long``, ``nmea_unterminated``, ``gga_duration_s``,
    ``gga_rate_hz``, ``gga_max_gap_s`` (from the GGA UTC times, unwrapped at midnight), and
    from the GNSS decoder: ``gnss_fixes``, ``gnss_fix_quality``, ``gnss_sigma_median_m``
    ([E, N, U] or None), ``gnss_fixes_with_velocity``.
    """
    data = path.read_bytes()
    framer = NmeaFramer()
    types: Counter[str] = Counter()
    talkers: Counter[str] = Counter()
    quality: Counter[str] = Counter()
    gga_tod: list[float] = []
    for sentence in framer.feed(data):
        kind = sentence_type(sentence)
        types[kind] += 1
        if not kind.startswith("P"):
            talkers[sentence[1:3]] += 1
        if kind == "GGA":
            fields = sentence.split(",")
            quality[fields[6] or "empty"] += 1
            tod = seconds_of_day(fields[1])
            if tod is not None:
                gga_tod.append(tod)
    # Midnight: time of day jumps back by about a day.
    times = list(np.asarray(gga_tod) + 86400.0 * np.cumsum(np.r_[0.0, np.diff(gga_tod)] < -43200.0))
    duration, rate, gap = _gaps(times)
    decoder = GnssDecoder()
    fixes = decoder.decode(0.0, data) + decoder.flush()
    sigma = np.median([f.sigma for f in fixes], axis=0).tolist() if fixes else None
    c = framer.counters
    return {
        **_empty(),
        "format": "nmea",
        "bytes": len(data),
        "nmea_sentences": c["sentences"],
        "nmea_bad_checksum": c["bad_checksum"],
        "nmea_types": dict(types.most_common()),
        "nmea_talkers": dict(talkers.most_common()),
        "nmea_dropped_bytes": c["dropped_bytes"],
        "nmea_too_long": c["too_long"],
        "nmea_unterminated": c["unterminated"],
        "gga_fix_quality": dict(sorted(quality.items())),
        "gga_duration_s": duration,
        "gga_rate_hz": rate,
        "gga_max_gap_s": gap,
        "gnss_fixes": len(fixes),
        "gnss_fix_quality": dict(sorted(Counter(str(int(f.fix_quality)) for f in fixes).items())),
        "gnss_sigma_median_m": sigma,
        "gnss_fixes_with_velocity": sum(f.velocity is not None for f in fixes),
    }


def inspect_tlog(path: Path) -> dict:
    """A MAVLink telemetry log (8-byte µs timestamp before every frame), parsed by pymavlink
    with robust parsing (ardupilotmega dialect, a superset of common).

    Extra keys: ``bytes``, ``mavlink_duration_s``, ``mavlink_max_gap_s`` (longest silence
    between any two messages: link outages), ``mavlink_rate_hz`` per type,
    ``mavlink_heartbeats_by_system`` (``{"1": n, "255": n}``), ``mavlink_protocol``
    (``{"1": frames, "2": frames}``), ``gps_fix_type`` (GPS_RAW_INT fix_type counts).
    """
    from pymavlink import mavutil  # heavy import, only needed here

    conn = mavutil.mavlink_connection(str(path), robust_parsing=True, dialect="ardupilotmega")
    counts: Counter[str] = Counter()
    heartbeats: Counter[str] = Counter()
    protocol: Counter[str] = Counter()
    fix_type: Counter[str] = Counter()
    stamps: list[float] = []
    try:
        while (msg := conn.recv_msg()) is not None:
            kind = msg.get_type()
            counts[kind] += 1
            if kind == "BAD_DATA":
                continue
            stamps.append(msg._timestamp)
            protocol["2" if msg.get_msgbuf()[0] == 0xFD else "1"] += 1
            if kind == "HEARTBEAT":
                heartbeats[str(msg.get_srcSystem())] += 1
            elif kind == "GPS_RAW_INT":
                fix_type[str(msg.fix_type)] += 1
    finally:
        conn.close()
    bad = counts.pop("BAD_DATA", 0)
    duration, _, gap = _gaps(stamps)
    return {
        **_empty(),
        "format": "tlog",
        "bytes": path.stat().st_size,
        "mavlink_messages": dict(counts.most_common()),
        "mavlink_bad_data": bad,
        "mavlink_duration_s": duration,
        "mavlink_max_gap_s": gap,
        "mavlink_rate_hz": {k: n / duration for k, n in counts.most_common()} if duration > 0 else {},
        "mavlink_heartbeats_by_system": dict(sorted(heartbeats.items(), key=lambda kv: int(kv[0]))),
        "mavlink_protocol": dict(sorted(protocol.items())),
        "gps_fix_type": dict(sorted(fix_type.items())),
    }


def inspect_mcap(path: Path) -> dict:
    """A recording (``companion.recording.inspect_recording``), plus its GNSS link decoded
    again: ``gnss_fixes`` and ``gnss_fix_quality`` (how long the flight had RTK fixed)."""
    decoder, fixes = GnssDecoder(), []
    for r in read_recording(path):
        if isinstance(r, RawRecord) and r.link == GNSS_LINK:
            fixes += decoder.decode(r.t, r.data)
    fixes += decoder.flush()
    return {**_empty(), "format": "mcap", **inspect_recording(path), "gnss_fixes": len(fixes),
            "gnss_fix_quality": dict(sorted(Counter(str(int(f.fix_quality)) for f in fixes).items()))}


INSPECTORS: dict[str, Callable[[Path], dict]] = {"nmea": inspect_nmea, "tlog": inspect_tlog, "mcap": inspect_mcap}
"""Format → inspector."""


def inspect_path(path: str | Path) -> dict:
    """Summary dict of the capture at ``path`` (see the module docstring).

    Raises ``ValueError`` for a file that is no known capture or whose format has no
    inspector, ``OSError`` when it cannot be read.
    """
    path = Path(path)
    with path.open("rb") as f:
        fmt = detect_format(f.read(_SNIFF_BYTES))
    inspector = INSPECTORS.get(fmt)
    if inspector is None:
        what = "not an NMEA capture, MAVLink tlog or recording" if fmt == "unknown" else f"no inspector for {fmt}"
        raise ValueError(f"{path}: {what}")
    return inspector(path)


FIX_QUALITY_LABELS = {
    "0": "invalid", "1": "single", "2": "DGPS", "3": "PPS", "4": "RTK fixed", "5": "RTK float",
    "6": "dead reckoning", "7": "manual", "8": "simulation", "empty": "no fix field",
}
"""NMEA GGA fix quality codes (field 6) as an operator reads them."""


def _counts_table(title: str, counts: dict[str, int], rates: dict[str, float] | None = None,
                  labels: dict[str, str] | None = None) -> list[str]:
    if not counts:
        return []
    names = {k: f"{k} {labels[k]}" if labels and k in labels else k for k in counts}
    width = max(len(v) for v in names.values())
    lines = [f"  {title}"]
    for k, n in counts.items():
        rate = f"  {rates[k]:8.2f} Hz" if rates and k in rates else ""
        lines.append(f"    {names[k]:<{width}}  {n:>8d}{rate}")
    return lines


def _nmea_lines(s: dict) -> list[str]:
    sigma = s["gnss_sigma_median_m"]
    lines = [
        f"  NMEA sentences     {s['nmea_sentences']:>8d} valid, {s['nmea_bad_checksum']} bad checksum, "
        f"{s['nmea_too_long']} too long, {s['nmea_unterminated']} unterminated",
        f"  other bytes        {s['nmea_dropped_bytes']:>8d} (binary frames, comments, noise)",
        f"  GGA                {s['gga_rate_hz']:8.2f} Hz over {s['gga_duration_s']:.1f} s, "
        f"largest gap {s['gga_max_gap_s']:.2f} s",
        f"  fixes              {s['gnss_fixes']:>8d} ({s['gnss_fixes_with_velocity']} with velocity), median sigma "
        + ("n/a" if sigma is None else "E {:.3f} N {:.3f} U {:.3f} m".format(*sigma)),
    ]
    lines += _counts_table("talkers", s["nmea_talkers"])
    lines += _counts_table("sentence types", s["nmea_types"])
    lines += _counts_table("GGA fix quality", s["gga_fix_quality"], labels=FIX_QUALITY_LABELS)
    lines += _counts_table("decoded fixes by quality", s["gnss_fix_quality"], labels=FIX_QUALITY_LABELS)
    return lines


def _tlog_lines(s: dict) -> list[str]:
    lines = [
        f"  MAVLink messages   {sum(s['mavlink_messages'].values()):>8d} over {s['mavlink_duration_s']:.1f} s, "
        f"{s['mavlink_bad_data']} bad data, largest gap {s['mavlink_max_gap_s']:.2f} s",
    ]
    lines += _counts_table("heartbeats by system", s["mavlink_heartbeats_by_system"])
    lines += _counts_table("GPS_RAW_INT fix type", s["gps_fix_type"])
    lines += _counts_table("message types", s["mavlink_messages"], s["mavlink_rate_hz"])
    return lines


def _detail(detail: dict) -> str:
    """An event's detail, its reason first (what an operator looks for)."""
    items = sorted(detail.items(), key=lambda kv: kv[0] != "reason")
    return ", ".join(f"{v}" if k == "reason" else f"{k}={v}" for k, v in items)


def _mcap_lines(s: dict) -> list[str]:
    state = "complete" if s["complete"] else "TRUNCATED"
    lines = [
        f"  recording          {s['file_bytes']:>8d} bytes, {s['duration_s']:.1f} s, {state}"
        + (f" ({s['error']})" if s["error"] else ""),
        f"  damage             {s['corrupt_chunks']:>8d} corrupt chunk(s) skipped ({s['corrupt_bytes']} bytes), "
        f"{s['bad_records']} malformed record(s)",
        f"  estimates          {s['estimates']:>8d}, setpoints {s['setpoints']}",
    ]
    lines += _counts_table("links (chunks)", {k: v["chunks"] for k, v in s["links"].items()})
    lines += _counts_table("GNSS fixes by quality", s["gnss_fix_quality"], labels=FIX_QUALITY_LABELS)
    lines += _counts_table("setpoint sources", s["setpoint_sources"])
    if s["timeline"]:
        t0 = s["t_start"]
        lines.append(f"  events (time from the first record, of {sum(s['events'].values())})")
        lines += [f"    {e['t'] - t0:8.2f} s  {e['kind']:<16s} {_detail(e['detail'])}" for e in s["timeline"]]
    return lines


FORMATTERS: dict[str, Callable[[dict], list[str]]] = {"nmea": _nmea_lines, "tlog": _tlog_lines, "mcap": _mcap_lines}
"""Format → table lines; formats without one are listed key by key."""


def format_inspect(summary: dict) -> str:
    """Human-readable table of an ``inspect_path`` summary."""
    s = summary
    lines = [f"format: {s['format']}" + (f"  ({s['bytes']} bytes)" if "bytes" in s else "")]
    formatter = FORMATTERS.get(s["format"])
    if formatter is not None:
        lines += formatter(s)
    else:
        lines += [f"  {k}: {v}" for k, v in s.items() if k != "format"]
    return "\n".join(lines)
