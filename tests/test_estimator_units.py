"""Estimator core and measurement units: Jacobians against numerical differentiation,
axis separation of the magnetometer and FC-attitude updates, gating maths."""
from __future__ import annotations

import math

import numpy as np
import pytest

from estimator import quaternion as quat
from estimator.ekf import (DELTA_ZERO, ErrorStateEKF, Innovation, Nominal, NoiseParams, chi2_quantile, inject,
                           integrate, inverse_spd, predict_mean)
from estimator.fusion import attitude, gnss, mag, velocity
from estimator.magcal import MagCalibration
from estimator.measurements import AttitudeSample, FixQuality, GnssFix, MagSample

NOISE = NoiseParams()
IMU = (0.8, -1.1, 2.3, 3.0, -4.0, 15.0)


def _state(rng, euler=(0.4, -1.2, 2.0)) -> tuple:
    q = quat.from_euler(np.array(euler))
    return tuple(np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 3, 3), q,
                                 rng.normal(0, 0.02, 3), rng.normal(0, 0.1, 3)]).tolist())


def _error(x1: tuple, x0: tuple) -> np.ndarray:
    """Error state δx with x1 = x0 ⊕ δx (world-frame attitude error)."""
    a1, a0 = np.array(x1), np.array(x0)
    dth = quat.log(quat.multiply(a1[6:10], quat.conjugate(a0[6:10])))
    return np.concatenate([a1[0:3] - a0[0:3], dth, a1[3:6] - a0[3:6], a1[10:13] - a0[10:13], a1[13:16] - a0[13:16]])


def _random_cov(rng, scale=1e-4) -> np.ndarray:
    L = rng.normal(0, 1, (15, 15))
    return scale * (L @ L.T / 15 + 0.1 * np.eye(15))


def _numeric_H(build, x, imu, dt, eps=1e-7) -> np.ndarray:
    """d residual / d δx; residual = z - h(x) so the model Jacobian is minus this."""
    r0 = build(Nominal(x, imu), dt).residual
    J = np.zeros((len(r0), 15))
    for i in range(15):
        d = np.zeros(15)
        d[i] = eps
        rp = build(Nominal(inject(x, d), imu), dt).residual
        rm = build(Nominal(inject(x, -d), imu), dt).residual
        J[:, i] = -(rp - rm) / (2 * eps)
    return J


@pytest.mark.parametrize("samples", [1, 4])
def test_transition_matches_numerical_propagation(samples):
    """Φ against the derivative of the nominal step, over one IMU sample and over a
    down-sampled interval of four."""
    rng = np.random.default_rng(1)
    core = ErrorStateEKF(NOISE)
    x = _state(rng)
    dt = 0.0025
    d, u0 = DELTA_ZERO, IMU
    for k in range(samples):
        u1 = tuple(np.array(IMU) + 0.3 * (k + 1))
        d, u0 = integrate(d, u0, u1, dt), u1
    x1, R, a_w = predict_mean(x, d)
    phi = core.transition(R, a_w, d[10])
    eps = 1e-6
    num = np.zeros((15, 15))
    for i in range(15):
        e = np.zeros(15)
        e[i] = eps
        xp, _, _ = predict_mean(inject(x, e), d)
        xm, _, _ = predict_mean(inject(x, -e), d)
        num[:, i] = (_error(xp, x1) - _error(xm, x1)) / (2 * eps)
    # Φ is linearised about the mid-interval attitude and the mean force: exact to
    # O(ω T) in the bias columns, O(jerk T) in the attitude ones.
    T = d[10]
    np.testing.assert_allclose(phi, num, atol=2e-6 * (T / 0.0025) ** 2 + 1e-9)


def test_process_noise_scales_with_dt():
    core = ErrorStateEKF(NOISE)
    q1, q2 = core.process_noise(0.001), core.process_noise(0.002)
    np.testing.assert_allclose(q2[3:6, 3:6], 2 * q1[3:6, 3:6])
    np.testing.assert_allclose(q2[6:9, 6:9], 2 * q1[6:9, 6:9])
    assert q1[4, 4] == pytest.approx(NOISE.gyro_noise ** 2 * 0.001)


@pytest.mark.parametrize("euler", [(0.4, -1.2, 2.0), (math.pi, 0.3, -1.0), (0.2, math.pi / 2, 0.5)])
def test_gnss_position_jacobian(euler):
    rng = np.random.default_rng(2)
    x = _state(rng, euler)
    fix = GnssFix(0.0, np.array([1.0, 2.0, 3.0]), np.full(3, 0.01), FixQuality.RTK_FIXED)
    lever = np.array([0.1, -0.05, 0.2])
    build = lambda nom, dt: gnss.innovation(nom, dt, fix, lever, NOISE)  # noqa: E731
    inn = build(Nominal(x, IMU), 0.0012)
    np.testing.assert_allclose(inn.H, _numeric_H(build, x, IMU, 0.0012), atol=1e-6)


def test_gnss_sigma_floor_and_quality():
    fix = GnssFix(0.0, np.zeros(3), np.array([0.001, 0.001, 0.002]), FixQuality.RTK_FIXED)
    np.testing.assert_allclose(gnss.sigma(fix, NOISE), [0.005, 0.005, 0.005])
    floated = GnssFix(0.0, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FLOAT)
    assert np.all(gnss.sigma(floated, NOISE) >= 0.2)
    assert gnss.sigma(GnssFix(0.0, np.zeros(3), np.full(3, 0.01), FixQuality.INVALID), NOISE) is None
    wide = GnssFix(0.0, np.zeros(3), np.array([0.03, 0.03, 0.06]), FixQuality.RTK_FIXED)
    np.testing.assert_allclose(gnss.sigma(wide, NOISE), [0.03, 0.03, 0.06])


def test_gnss_velocity_jacobian_and_min_speed():
    rng = np.random.default_rng(3)
    x = _state(rng)
    lever = np.array([0.1, -0.05, 0.2])
    fix = GnssFix(0.0, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FIXED, velocity=np.array([3.0, -2.0]))
    build = lambda nom, dt: velocity.innovation(nom, dt, fix, lever, NOISE, 1.0)  # noqa: E731
    inn = build(Nominal(x, IMU), 0.0)
    np.testing.assert_allclose(inn.H, _numeric_H(build, x, IMU, 0.0), atol=1e-6)
    slow = GnssFix(0.0, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FIXED, velocity=np.array([0.3, 0.2]))
    assert velocity.innovation(Nominal(x, IMU), 0.0, slow, lever, NOISE, 1.0) is None


@pytest.mark.parametrize("euler", [(0.4, -1.2, 2.0), (math.pi, 0.0, 0.0), (0.0, math.pi / 2, 0.0), (2.0, 1.5707, 3.0)])
def test_attitude_jacobian_any_attitude(euler):
    rng = np.random.default_rng(4)
    x = _state(rng, euler)
    # The FC sees a small tilt difference, then a large heading difference about world z.
    tilt = quat.multiply(quat.exp(np.array([0.01, -0.02, 0.0])), np.array(x[6:10]))
    sample = AttitudeSample(0.0, quat.multiply(quat.exp(np.array([0.0, 0.0, 0.3])), tilt))
    build = lambda nom, dt: attitude.innovation(nom, dt, sample, NOISE)  # noqa: E731
    inn = build(Nominal(x, IMU), 0.0)
    np.testing.assert_allclose(inn.H, _numeric_H(build, x, IMU, 0.0), atol=1e-5)
    # A pure heading difference of the FC estimate is invisible to the tilt measurement.
    np.testing.assert_allclose(inn.residual, [0.02, 0.01], atol=2e-3)
    assert np.all(np.abs(inn.H[:, 5]) < 0.05)  # only as large as the residual


@pytest.mark.parametrize("euler", [(0.4, -1.2, 2.0), (math.pi, 0.2, 1.0), (0.3, math.pi / 2 - 1e-3, -2.0)])
def test_mag_jacobian_any_attitude(euler):
    rng = np.random.default_rng(5)
    x = _state(rng, euler)
    earth = np.array([0.02, 0.45, -0.89])
    field = quat.rotate_inverse(np.array(x[6:10]), earth)
    sample = MagSample(0.0, field)
    build = lambda nom, dt: mag.innovation(nom, dt, sample, MagCalibration(), 0.05, NOISE, None)  # noqa: E731
    inn = build(Nominal(x, IMU), 0.0)
    np.testing.assert_allclose(inn.H, _numeric_H(build, x, IMU, 0.0), atol=1e-5)
    expected = quat.wrap_angle(0.5 * math.pi - 0.05 - math.atan2(earth[1], earth[0]))
    assert inn.residual[0] == pytest.approx(expected, abs=1e-9)


def _fuse(inn: Innovation, x, P):
    core = ErrorStateEKF(NOISE)
    x1, P1, ok, _ = core.correct(x, P, inn)
    assert ok
    return x1, P1


def test_mag_update_cannot_change_roll_pitch():
    rng = np.random.default_rng(6)
    x = _state(rng, (0.7, -0.6, 1.0))
    P = _random_cov(rng, 1e-2)  # strongly correlated tilt and heading
    earth = np.array([0.0, 0.45, -0.89])
    true_q = quat.multiply(quat.exp(np.array([0.05, -0.04, 0.3])), np.array(x[6:10]))
    inn = mag.innovation(Nominal(x, IMU), 0.0, MagSample(0.0, quat.rotate_inverse(true_q, earth)),
                         MagCalibration(), 0.0, NOISE, None)
    x1, P1 = _fuse(inn, x, P)
    rot = quat.log(quat.multiply(np.array(x1[6:10]), quat.conjugate(np.array(x[6:10]))))
    assert abs(rot[2]) > 0.01  # heading did move
    np.testing.assert_allclose(rot[:2], 0.0, atol=1e-14)
    e0, e1 = quat.to_euler(np.array(x[6:10])), quat.to_euler(np.array(x1[6:10]))
    np.testing.assert_allclose(e1[:2], e0[:2], atol=1e-12)
    assert np.all(np.linalg.eigvalsh(P1) > 0)


def test_attitude_update_cannot_change_yaw():
    rng = np.random.default_rng(7)
    x = _state(rng, (0.2, 0.1, 1.0))
    P = _random_cov(rng, 1e-2)
    q_fc = quat.multiply(quat.exp(np.array([0.03, -0.02, 0.5])), np.array(x[6:10]))
    inn = attitude.innovation(Nominal(x, IMU), 0.0, AttitudeSample(0.0, q_fc), NOISE)
    x1, _ = _fuse(inn, x, P)
    rot = quat.log(quat.multiply(np.array(x1[6:10]), quat.conjugate(np.array(x[6:10]))))
    assert np.linalg.norm(rot[:2]) > 0.005
    assert abs(rot[2]) < 1e-14


def test_update_is_joseph_consistent_and_reduces_uncertainty():
    rng = np.random.default_rng(8)
    x = _state(rng)
    P = _random_cov(rng)
    fix = GnssFix(0.0, np.array(x[0:3]) + 0.01, np.full(3, 0.01), FixQuality.RTK_FIXED)
    inn = gnss.innovation(Nominal(x, IMU), 0.0, fix, np.zeros(3), NOISE)
    x1, P1 = _fuse(inn, x, P)
    np.testing.assert_allclose(P1, P1.T, atol=0)
    assert np.trace(P1[:3, :3]) < np.trace(P[:3, :3])
    assert np.all(np.linalg.eigvalsh(P1) > 0)
    np.testing.assert_allclose(np.array(x1[0:3]) - np.array(x[0:3]),
                               (P[:3, :3] @ np.linalg.inv(P[:3, :3] + 1e-4 * np.eye(3)) @ np.full(3, 0.01)), rtol=1e-6)


def test_recovery_inflation_always_accepts():
    rng = np.random.default_rng(9)
    x = _state(rng)
    P = _random_cov(rng, 1e-6)
    fix = GnssFix(0.0, np.array(x[0:3]) + 5.0, np.full(3, 0.01), FixQuality.RTK_FIXED)
    inn = gnss.innovation(Nominal(x, IMU), 0.0, fix, np.zeros(3), NOISE)
    core = ErrorStateEKF(NOISE)
    _, _, ok, nis = core.correct(x, P, inn, gate=chi2_quantile(0.9999, 3))
    assert not ok and nis > 1e4
    x1, _, ok, nis = core.correct(x, P, inn, gate=chi2_quantile(0.9999, 3), recover=True)
    assert ok and nis < 1.0 + 1e-3  # a / (1 + a)
    np.testing.assert_allclose(np.array(x1[0:3]) - np.array(x[0:3]), 5.0, atol=0.02)


def test_chi2_quantile_and_small_inverse():
    assert chi2_quantile(0.99, 1) == pytest.approx(6.6349, abs=1e-3)
    assert chi2_quantile(0.95, 2) == pytest.approx(5.9915, abs=1e-3)
    assert chi2_quantile(0.9999, 3) == pytest.approx(21.108, abs=1e-2)
    rng = np.random.default_rng(10)
    for m in (1, 2, 3):
        L = rng.normal(size=(m, m))
        S = L @ L.T + np.eye(m)
        np.testing.assert_allclose(inverse_spd(S) @ S, np.eye(m), atol=1e-12)
