"""Exact WGS-84 conversions: geodetic (lat, lon, h) <-> ECEF <-> local ENU.

Angles in radians unless a name ends in ``_deg``; heights are ellipsoidal metres.
All functions are vectorised: geodetic arrays are ``(..., 3)`` = ``[lat, lon, h]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


def geodetic_to_ecef(lla: np.ndarray) -> np.ndarray:
    """ECEF position (m) of geodetic ``[lat, lon, h]``."""
    lla = np.asarray(lla, dtype=float)
    lat, lon, h = np.moveaxis(lla, -1, 0)
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.stack(
        [(n + h) * cl * np.cos(lon), (n + h) * cl * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * sl], axis=-1
    )


def ecef_to_geodetic(xyz: np.ndarray) -> np.ndarray:
    """Geodetic ``[lat, lon, h]`` of ECEF points.

    Bowring's starting value refined by Newton-like iterations on the latitude: three
    rounds bring the error below 1e-9 m anywhere near the Earth's surface.
    """
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = np.moveaxis(xyz, -1, 0)
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    theta = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + WGS84_EP2 * WGS84_B * np.sin(theta) ** 3, p - WGS84_E2 * WGS84_A * np.cos(theta) ** 3)
    for _ in range(3):
        sl = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        h = p / np.maximum(np.cos(lat), 1e-15) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    # This height form stays accurate at the poles where p / cos(lat) does not.
    h = p * cl + z * sl - WGS84_A * WGS84_A / n
    return np.stack([lat, lon, h], axis=-1)


def enu_rotation(lat: float, lon: float) -> np.ndarray:
    """Matrix whose rows are the local east, north, up unit vectors in ECEF, (3, 3)."""
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


@dataclass(frozen=True)
class LocalFrame:
    """A local ENU tangent frame at a geodetic origin (radians, metres)."""

    lat: float
    lon: float
    height: float

    @classmethod
    def from_degrees(cls, lat_deg: float, lon_deg: float, height: float) -> "LocalFrame":
        return cls(np.radians(lat_deg), np.radians(lon_deg), float(height))

    @property
    def origin_ecef(self) -> np.ndarray:
        return geodetic_to_ecef(np.array([self.lat, self.lon, self.height]))

    @property
    def rotation(self) -> np.ndarray:
        return enu_rotation(self.lat, self.lon)

    def to_enu(self, lla: np.ndarray) -> np.ndarray:
        """ENU position (m), ``(..., 3)``, of geodetic points ``[lat, lon, h]`` (radians)."""
        d = geodetic_to_ecef(lla) - self.origin_ecef
        return d @ self.rotation.T

    def to_geodetic(self, enu: np.ndarray) -> np.ndarray:
        """Geodetic ``[lat, lon, h]`` (radians, m) of ENU positions, ``(..., 3)``."""
        ecef = np.asarray(enu, dtype=float) @ self.rotation + self.origin_ecef
        return ecef_to_geodetic(ecef)
