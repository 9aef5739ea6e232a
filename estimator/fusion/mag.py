"""Magnetometer heading, tilt-compensated, fused so it cannot move roll or pitch.

The calibrated body field is rotated into the world with the estimated attitude,
``m_w = R m_b``, and its horizontal direction compared with the Earth field's, which points
``declination`` east of north: ``ψ_earth = π/2 - D`` in ENU. No Euler angles, any attitude.

With ``m_w,est = Exp(-δθ) m_w,true`` the heading residual ``r = ψ_earth - atan2(m_y, m_x)``
has the exact linearisation ``r = δθ_z - m_z (m_x δθ_x + m_y δθ_y) / |m_h|²``: the tilt
terms are how a vertical field component turns a tilt error into a heading error. They
stay in H (so S accounts for our tilt uncertainty and its correlation with heading), but
the tilt rows of the gain are frozen: the magnetometer never corrects roll or pitch
(the Joseph update keeps P consistent for that gain).

Noise: isotropic σ on the unit field gives ``σ_ψ = σ / |m_h|``.
"""
from __future__ import annotations

import math

import numpy as np

from ..ekf import N_ERR, TILT, Innovation, Nominal, NoiseParams
from ..magcal import MagCalibration
from ..measurements import MagSample
from ..quaternion import wrap_angle


def innovation(nom: Nominal, dt: float, sample: MagSample, calibration: MagCalibration,
               declination: float, noise: NoiseParams, norm_tolerance: float | None,
               min_horizontal: float = 0.1) -> Innovation | None:
    """Heading innovation (1,), or None when the field is disturbed (its calibrated norm is
    off 1 by more than ``norm_tolerance``; None skips that check, for an uncalibrated
    sensor in arbitrary units) or too vertical to give a heading."""
    field_b = calibration.apply(np.asarray(sample.field, dtype=float))
    norm = float(np.linalg.norm(field_b))
    if not math.isfinite(norm) or norm == 0.0:
        return None
    if norm_tolerance is not None and abs(norm - 1.0) > norm_tolerance:
        return None
    m = nom.rotation_at(dt) @ (field_b / norm)
    residual, h = heading_residual(m, declination, min_horizontal)
    if h is None:
        return None
    H = np.zeros((1, N_ERR))
    H[0, 3:6] = h
    return Innovation(np.array([residual]), H, np.array([[noise.mag_sigma ** 2 / (m[0] * m[0] + m[1] * m[1])]]),
                      frozen=TILT)


def heading_residual(m: np.ndarray, declination: float,
                     min_horizontal: float = 0.1) -> tuple[float, np.ndarray | None]:
    """Heading residual of a unit field ``m`` rotated into the world with the estimated
    attitude, and its row (3,) with respect to the world-frame attitude error (see the
    module docstring); ``(nan, None)`` when the field is too vertical to give a heading."""
    h2 = m[0] * m[0] + m[1] * m[1]
    if h2 < min_horizontal ** 2:
        return float("nan"), None
    h = np.array([-m[2] * m[0] / h2, -m[2] * m[1] / h2, 1.0])
    return float(wrap_angle(0.5 * math.pi - declination - math.atan2(m[1], m[0]))), h
