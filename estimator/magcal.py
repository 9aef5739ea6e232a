"""Magnetometer hard- and soft-iron calibration by a general ellipsoid fit.

A distorted magnetometer measures ``raw = S m + b`` for the true (unit) field ``m``: the
hard-iron offset ``b`` and the soft-iron matrix ``S``. Over a rotation sequence the raw
points lie on the ellipsoid ``(x - b)ᵀ (S Sᵀ)⁻¹ (x - b) = 1``. A linear least-squares fit of
the general quadric ``xᵀ M x + 2 gᵀ x = 1`` gives the centre ``b = -M⁻¹ g`` and the shape;
the calibration is ``m = W (raw - b)`` with ``W = (M / k)^½`` the symmetric square root
(``k = 1 + bᵀ M b``), which maps the ellipsoid onto the unit sphere.

A rotation part of ``S`` (non-symmetric soft iron, or a misaligned sensor) is invisible to
any fit of field magnitudes alone and remains as a heading error; keep the sensor aligned.

Two checks keep a fit of too narrow a rotation from being accepted. Coverage is measured on
the raw directions about the fitted centre, not on the calibrated output: the soft-iron
matrix of an under-determined fit stretches a small patch over much of the sphere (a 6 %
patch read as 44 % that way). And a design matrix whose condition number exceeds
``MAX_CONDITION`` (about 7 for a full rotation, 15 for a hemisphere, 50-150 for a 6 %
patch) is refused as degenerate: its ellipsoid, centre included, is not determined.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MagCalibration:
    """``calibrated = matrix @ (raw - offset)``; ``offset`` (3,) raw units, ``matrix``
    (3, 3) symmetric. ``fitted`` is False for the identity default, whose output has the
    sensor's own units (then the filter cannot check the field norm for interference).
    ``residual_rms``: RMS of ``|calibrated| - 1`` over the fit data; ``coverage``: share
    of 32 evenly spread directions the raw data visited about the fitted centre (0-1)."""

    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    fitted: bool = False
    residual_rms: float = float("nan")
    coverage: float = float("nan")

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """Calibrated field of raw samples ``(..., 3)``."""
        return (np.asarray(raw, dtype=float) - self.offset) @ self.matrix.T


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


_BINS = _fibonacci_sphere(32)

MAX_CONDITION = 30.0
"""Largest condition number of the (centred, scaled) design matrix accepted by the fit."""


def coverage(unit_vectors: np.ndarray) -> float:
    """Share of 32 evenly spread direction bins hit by the unit vectors ``(n, 3)``."""
    nearest = np.argmax(unit_vectors @ _BINS.T, axis=1)
    return len(np.unique(nearest)) / len(_BINS)


def fit_ellipsoid(raw: np.ndarray, min_coverage: float = 0.0) -> MagCalibration:
    """Hard/soft-iron calibration from raw samples ``(n, 3)`` taken while rotating.

    Raises ValueError when the data do not determine an ellipsoid (too few points, a
    planar rotation, a non-convex quadric) or cover fewer directions than ``min_coverage``.
    """
    raw = np.asarray(raw, dtype=float)
    if raw.ndim != 2 or raw.shape[1] != 3 or len(raw) < 9:
        raise ValueError("need at least 9 samples of shape (n, 3)")
    # Centre and scale first so the design matrix is well conditioned for any raw unit.
    mu = raw.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((raw - mu) ** 2, axis=1))))
    x, y, z = ((raw - mu) / scale).T
    D = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z], axis=1)
    s = np.linalg.svd(D, compute_uv=False)
    if s[-1] < s[0] / MAX_CONDITION:
        raise ValueError(f"rotation sequence does not determine an ellipsoid (degenerate data: condition "
                         f"number {s[0] / max(s[-1], 1e-300):.3g} > {MAX_CONDITION:g}); rotate through more attitudes")
    v, *_ = np.linalg.lstsq(D, np.ones(len(raw)), rcond=None)
    M = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    g = v[6:9]
    centre = -np.linalg.solve(M, g)
    k = 1.0 + centre @ M @ centre
    evals, evecs = np.linalg.eigh(M / k)
    if k <= 0.0 or np.any(evals <= 0.0):
        raise ValueError("fitted quadric is not an ellipsoid")
    W = (evecs * np.sqrt(evals)) @ evecs.T / scale
    cal = MagCalibration(offset=mu + scale * centre, matrix=W, fitted=True)
    norms = np.linalg.norm(cal.apply(raw), axis=1)
    centred = raw - cal.offset
    cov = coverage(centred / np.linalg.norm(centred, axis=1)[:, None])
    if cov < min_coverage:
        raise ValueError(f"rotation sequence covers {cov:.0%} of directions, need {min_coverage:.0%}")
    return MagCalibration(offset=cal.offset, matrix=W, fitted=True,
                          residual_rms=float(np.sqrt(np.mean((norms - 1.0) ** 2))), coverage=cov)
