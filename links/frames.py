"""NED/FRD (PX4, MAVLink) ↔ ENU/FLU (everything inside this project).

The only place frames are converted. Vectors are (..., 3), quaternions Hamilton
[w, x, y, z] (..., 4), body → world.

ENU ↔ NED swaps x/y and negates z; FLU ↔ FRD negates y and z. Both maps are their own
inverse. For attitude, q_enu_flu = q_enu_ned ⊗ q_ned_frd ⊗ q_frd_flu, where q_enu_ned is
the reflection-free rotation taking NED axes to ENU (180° about (1, 1, 0)/√2) and q_frd_flu
is 180° about x.
"""
from __future__ import annotations

import numpy as np

from estimator import quaternion as quat

_S = np.sqrt(0.5)
_Q_ENU_NED = np.array([0.0, _S, _S, 0.0])
_Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """World vector(s) (..., 3) NED → ENU (also ENU → NED)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


enu_to_ned = ned_to_enu


def frd_to_flu(v: np.ndarray) -> np.ndarray:
    """Body vector(s) (..., 3) FRD → FLU (also FLU → FRD)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


flu_to_frd = frd_to_flu


def q_ned_frd_to_enu_flu(q: np.ndarray) -> np.ndarray:
    """Attitude (..., 4) body FRD → world NED  →  body FLU → world ENU."""
    return quat.multiply(quat.multiply(_Q_ENU_NED, np.asarray(q, dtype=float)), _Q_FRD_FLU)


def q_enu_flu_to_ned_frd(q: np.ndarray) -> np.ndarray:
    """Attitude (..., 4) body FLU → world ENU  →  body FRD → world NED."""
    return quat.multiply(quat.multiply(quat.conjugate(_Q_ENU_NED), np.asarray(q, dtype=float)), quat.conjugate(_Q_FRD_FLU))


def yaw_ned_to_enu(yaw: np.ndarray) -> np.ndarray:
    """Heading from north, clockwise (NED yaw) → ENU yaw (from east, counter-clockwise)."""
    return quat.wrap_angle(np.pi / 2 - np.asarray(yaw, dtype=float))
