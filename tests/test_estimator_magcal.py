"""Magnetometer calibration: ellipsoid fit recovers hard/soft iron; heading after it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from estimator import Estimator, EstimatorConfig, fit_ellipsoid
from estimator import quaternion as quat
from estimator import synthetic as syn

SOFT = np.array([[1.3, 0.15, -0.1], [0.15, 0.8, 0.1], [-0.1, 0.1, 1.1]])
HARD = np.array([0.4, -0.3, 0.25])
EARTH = np.array([0.05, 0.45, -0.89])


def _dance(n=300, seed=0, scale=1.0, noise=0.01):
    """Raw samples of a hand-held calibration dance: random attitudes, distorted sensor."""
    rng = np.random.default_rng(seed)
    q = quat.normalize(rng.normal(size=(n, 4)))
    field = quat.rotate_inverse(q, np.broadcast_to(EARTH / np.linalg.norm(EARTH), (n, 3)))
    field = field + rng.normal(0.0, noise, (n, 3))
    return scale * (field @ SOFT.T + HARD)


@pytest.mark.parametrize("scale", [1.0, 48.0])  # unit field, or µT: the fit is unit-free
def test_fit_recovers_hard_and_soft_iron(scale):
    cal = fit_ellipsoid(_dance(scale=scale))
    np.testing.assert_allclose(cal.offset, scale * HARD, atol=0.01 * scale)
    np.testing.assert_allclose(cal.matrix @ (scale * SOFT), np.eye(3), atol=0.01)
    np.testing.assert_allclose(cal.matrix, cal.matrix.T, atol=1e-12)
    assert cal.fitted and cal.residual_rms < 0.02 and cal.coverage > 0.9


def test_fit_refuses_degenerate_rotation():
    yaw = np.linspace(0, 2 * math.pi, 100)
    q = quat.exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))  # turning on the spot only
    raw = quat.rotate_inverse(q, np.broadcast_to(EARTH, (100, 3))) @ SOFT.T + HARD
    with pytest.raises(ValueError):
        fit_ellipsoid(raw)
    with pytest.raises(ValueError):
        fit_ellipsoid(_dance(n=40)[:, :], min_coverage=0.99)


def test_heading_after_calibration_within_one_degree():
    spec = syn.SyntheticSpec(duration=15.0, amplitude=(6.0, 4.0, 1.0), seed=6,
                             mag_matrix=tuple(map(tuple, SOFT)), mag_offset=tuple(HARD))
    run = syn.generate(spec)
    cal = fit_ellipsoid(_dance(seed=1))
    config = EstimatorConfig(mag_calibration=cal, mag_declination_rad=spec.declination)
    err = syn.evaluate(Estimator(config), run)
    k = err.t >= 3.0
    yaw = np.degrees(np.sqrt(np.mean(err.euler[k, 2] ** 2)))
    assert yaw <= 1.0
    # The same distorted sensor uncalibrated misleads the heading (and the gate).
    raw = syn.evaluate(Estimator(EstimatorConfig(mag_declination_rad=spec.declination)), run)
    assert np.degrees(np.sqrt(np.mean(raw.euler[k, 2] ** 2))) > 2 * yaw


def test_a_patch_is_not_a_calibration():
    """Attitudes within 28° of one (a 6 % cap of directions), noisy as a real sensor: the fit
    is refused as degenerate, or else its coverage, measured on the raw directions, is low."""
    rng = np.random.default_rng(4)
    z = rng.uniform(math.cos(math.radians(28.0)), 1.0, 400)
    phi = rng.uniform(0.0, 2 * math.pi, 400)
    r = np.sqrt(1 - z * z)
    u = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1) + rng.normal(0.0, 0.05, (400, 3))
    with pytest.raises(ValueError, match="degenerate|covers"):
        fit_ellipsoid(u @ SOFT.T + HARD, min_coverage=0.5)
