"""Magnetometer line protocol.

One sample per line, an NMEA-style proprietary sentence with the NMEA XOR checksum::

    $PCMAG,<seq>,<x>,<y>,<z>*hh\\r\\n

- ``seq``: sample counter 0..65535, +1 per sample, wrapping to 0 (a jump counts lost lines).
- ``x, y, z``: the field along the *sensor's* own axes, in the sensor's native unit
  (µT or gauss for a real chip; the simulator writes its normalised unit field), fixed
  point with 6 decimals (1e-6 of the unit, far below any magnetometer's noise).
  ``MagDecoderConfig.scale`` converts the unit, ``MagDecoderConfig.axes`` the mounting.

The lines share the NMEA framer, so they may be interleaved with other NMEA traffic on
the same port and survive split reads and line noise like GNSS sentences do.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from estimator.measurements import MagSample

from .nmea import NmeaFramer, encode_sentence, sentence_type

MAG_ADDRESS = "PCMAG"
SEQ_MODULO = 65536


def encode_mag_line(field_sensor: np.ndarray, seq: int) -> bytes:
    """``$PCMAG,seq,x,y,z*hh\\r\\n`` for a field (3,) in sensor axes and native unit."""
    x, y, z = (float(v) for v in field_sensor)
    return encode_sentence(f"{MAG_ADDRESS},{int(seq) % SEQ_MODULO},{x:.6f},{y:.6f},{z:.6f}")


AXES = ("x", "-x", "y", "-y", "z", "-z")
"""Accepted entries of ``MagDecoderConfig.axes``."""

_SEQ = re.compile(r"[0-9]{1,5}")
_VALUE = re.compile(r"-?[0-9]+\.[0-9]+")
"""The line's number formats: ``seq`` digits, ``x, y, z`` fixed point with a decimal point."""


@dataclass(frozen=True)
class MagDecoderConfig:
    """``$PCMAG`` lines → ``MagSample`` in body FLU.

    ``axes[i]`` names the sensor axis (with sign) that points along body axis i (forward,
    left, up): a chip mounted with x forward, y right, z down is ``("x", "-y", "-z")``.
    ``scale`` multiplies the sensor's unit into the unit the estimator is configured for.
    ``latency_s``: line arrival minus the sample's time of validity. ``max_field``: the
    largest |x|, |y|, |z| a line may carry, in sensor units (a chip's full scale: the
    AK09916's 4900 µT is 4.9e6 nT); a larger value is corruption. With ``scale`` at most
    1e12 the body field stays finite.
    """

    axes: tuple[str, str, str] = field(default=("x", "y", "z"), metadata={"choices": AXES})
    scale: float = field(default=1.0, metadata={"range": (1e-12, 1e12), "unit": "body unit per sensor unit"})
    latency_s: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})
    max_field: float = field(default=1e7, metadata={"range": (1e-9, 1e12), "unit": "sensor unit"})

    def __post_init__(self) -> None:
        if len(self.axes) != 3 or any(a not in AXES for a in self.axes):
            raise ValueError(f"mag axes must be three of {', '.join(AXES)}, got {self.axes!r}")
        if sorted(a[-1] for a in self.axes) != ["x", "y", "z"]:
            raise ValueError(f"mag axes must use each sensor axis once, got {self.axes!r}")

    @property
    def matrix(self) -> np.ndarray:
        """Sensor → body rotation (3, 3), scale included: ``field_body = matrix @ field_sensor``."""
        m = np.zeros((3, 3))
        for body_axis, name in enumerate(self.axes):
            m[body_axis, "xyz".index(name[-1])] = -self.scale if name.startswith("-") else self.scale
        return m


class MagDecoder:
    """Magnetometer bytes → ``MagSample`` (``Decoder`` protocol).

    ``t`` = arrival − ``latency_s``; field in body FLU (``config.matrix`` applied). Counters
    (plus the framer's): ``samples``, ``parse_errors`` (wrong field count, or a field not
    in the line's format — ``seq`` 0..65535 in digits, values fixed point with a decimal
    point: so NaN, inf, exponents, signs and spaces are refused, and so is a line cut short
    inside its last value by a bit flip that turned its ``.`` into ``*``, whose checksum
    matches one time in 256), ``out_of_range`` (a value beyond ``max_field``), ``ignored``
    (other sentences on the port), ``lost_lines`` (gaps in ``seq``), ``seq_jumps`` (``seq``
    going back or ahead by half its range or more: the sensor restarted, or a line was
    repeated or came late — not 65535 lost lines; counting goes on from the new ``seq``).
    Every sentence the
    framer passes is counted once: as a sample, a parse error, out of range or ignored.
    """

    def __init__(self, config: MagDecoderConfig | None = None) -> None:
        self.config = config or MagDecoderConfig()
        self.framer = NmeaFramer()
        self._matrix = self.config.matrix
        self._last_seq: int | None = None
        self._own = {"samples": 0, "parse_errors": 0, "out_of_range": 0, "ignored": 0, "lost_lines": 0,
                     "seq_jumps": 0}

    @property
    def counters(self) -> dict[str, int]:
        return {**self.framer.counters, **self._own}

    def decode(self, t: float, data: bytes) -> list[MagSample]:
        out: list[MagSample] = []
        for line in self.framer.feed(data):
            if sentence_type(line) != MAG_ADDRESS:
                self._own["ignored"] += 1
                continue
            fields = line[1:-3].split(",")[1:]
            if (len(fields) != 4 or not _SEQ.fullmatch(fields[0]) or int(fields[0]) >= SEQ_MODULO
                    or not all(_VALUE.fullmatch(v) for v in fields[1:])):
                self._own["parse_errors"] += 1
                continue
            seq = int(fields[0])
            value = np.array([float(v) for v in fields[1:]])
            if not np.all(np.abs(value) <= self.config.max_field):
                self._own["out_of_range"] += 1
                continue
            if self._last_seq is not None:
                gap = (seq - self._last_seq - 1) % SEQ_MODULO
                if gap < SEQ_MODULO // 2:
                    self._own["lost_lines"] += gap
                else:
                    self._own["seq_jumps"] += 1
            self._last_seq = seq
            self._own["samples"] += 1
            out.append(MagSample(t - self.config.latency_s, self._matrix @ value))
        return out
