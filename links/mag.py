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

import numpy as np

from .nmea import encode_sentence

MAG_ADDRESS = "PCMAG"
SEQ_MODULO = 65536


def encode_mag_line(field_sensor: np.ndarray, seq: int) -> bytes:
    """``$PCMAG,seq,x,y,z*hh\\r\\n`` for a field (3,) in sensor axes and native unit."""
    x, y, z = (float(v) for v in field_sensor)
    return encode_sentence(f"{MAG_ADDRESS},{int(seq) % SEQ_MODULO},{x:.6f},{y:.6f},{z:.6f}")
