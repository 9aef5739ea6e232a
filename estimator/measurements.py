"""Typed measurements and the navigation state, shared by links, sitl and the filter.

Frames: world ENU, body FLU. ``t`` is always the time at which the value was true, on the
process clock (float seconds); links and simulated sensors subtract their latency.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class ErrorBlock:
    """Named blocks of the (15,) error state and its (15, 15) covariance, in the order
    ``[δp, δθ, δv, δb_g, δb_a]`` — not the nominal state's (p, v, q, ...) order. Index a
    covariance by name (``P[ErrorBlock.VELOCITY, ErrorBlock.VELOCITY]``) or build one with
    :func:`error_covariance`. ``ATTITUDE`` is the world-frame rotation error (its z is
    heading)."""

    POSITION = slice(0, 3)
    ATTITUDE = slice(3, 6)
    VELOCITY = slice(6, 9)
    GYRO_BIAS = slice(9, 12)
    ACCEL_BIAS = slice(12, 15)
    SIZE = 15


def error_covariance(position: float, attitude: float, velocity: float, gyro_bias: float,
                     accel_bias: float) -> np.ndarray:
    """Diagonal (15, 15) error covariance from 1-σ values by name (m, rad, m/s, rad/s,
    m/s²), each a scalar or (3,): for :meth:`Estimator.initialize`."""
    P = np.zeros((ErrorBlock.SIZE, ErrorBlock.SIZE))
    for block, sigma in ((ErrorBlock.POSITION, position), (ErrorBlock.ATTITUDE, attitude),
                         (ErrorBlock.VELOCITY, velocity), (ErrorBlock.GYRO_BIAS, gyro_bias),
                         (ErrorBlock.ACCEL_BIAS, accel_bias)):
        P[block, block] = np.diag(np.broadcast_to(np.asarray(sigma, dtype=float) ** 2, (3,)))
    return P


class FixQuality(IntEnum):
    """NMEA GGA fix quality indicator."""

    INVALID = 0
    SINGLE = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    DEAD_RECKONING = 6


@dataclass(frozen=True, slots=True)
class ImuSample:
    """Gyro (rad/s) and specific force (m/s², +g up at rest) in body FLU, shape (3,) each."""

    t: float
    gyro: np.ndarray
    accel: np.ndarray


@dataclass(frozen=True, slots=True)
class GnssFix:
    """A GNSS position fix.

    ``position``: antenna position in local ENU (m), (3,). ``sigma``: 1-σ ENU accuracy (m),
    (3,), from GST where the receiver sends it, else from the fix quality. ``velocity``:
    horizontal ENU velocity ``[east, north]`` (m/s), (2,), where the receiver reports it
    (RMC/VTG speed over ground + course), else None; ``velocity_sigma`` its 1-σ per axis.
    ``lla``: the geodetic fix ``[lat, lon, h]`` (radians, m) it was converted from.
    """

    t: float
    position: np.ndarray
    sigma: np.ndarray
    fix_quality: FixQuality
    velocity: np.ndarray | None = None
    velocity_sigma: float | None = None
    lla: np.ndarray | None = None
    satellites: int = 0
    utc_time: float | None = None


@dataclass(frozen=True, slots=True)
class MagSample:
    """Magnetic field in body FLU (any consistent unit: the filter uses its direction), (3,)."""

    t: float
    field: np.ndarray


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """The flight controller's own attitude estimate, body -> world ``[w, x, y, z]``.

    Only its gravity direction (roll/pitch) is trusted; the FC's yaw is not an independent
    heading source.
    """

    t: float
    q: np.ndarray
    sigma_rad: float | None = None


@dataclass(slots=True)
class NavState:
    """Estimated state at time ``t``.

    ``p`` ENU position (m), ``v`` ENU velocity (m/s), ``q`` body -> world quaternion,
    ``omega`` bias-corrected body rate (rad/s), ``gyro_bias`` (rad/s), ``accel_bias`` (m/s²),
    ``covariance`` error-state covariance with blocks
    ``[δp, δθ, δv, δb_g, δb_a]`` (15, 15) where δθ is the world-frame attitude error: index
    it with :class:`ErrorBlock`.
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    covariance: np.ndarray | None = None

    @property
    def heading_sigma(self) -> float:
        """1-σ of the heading (rad): the world-z attitude error; inf without a covariance."""
        return float(np.sqrt(self.covariance[5, 5])) if self.covariance is not None else float("inf")
