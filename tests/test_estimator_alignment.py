"""Alignment: rest detected over the window (a wobble is not bias), heading from every mag
sample taken at rest, and an initial covariance its errors agree with."""
import math

import numpy as np
import pytest

from estimator import quaternion as quat
from estimator.alignment import Aligner, AlignmentConfig
from estimator.ekf import GRAVITY, NoiseParams
from estimator.magcal import MagCalibration
from estimator.measurements import FixQuality, GnssFix

RATE = 400.0
DECLINATION = 0.04
INCLINATION = math.radians(63.0)
EARTH = np.array([math.cos(INCLINATION) * math.sin(DECLINATION), math.cos(INCLINATION) * math.cos(DECLINATION),
                  -math.sin(INCLINATION)])
NOISE = NoiseParams()


def _aligner():
    a = Aligner(AlignmentConfig(), NOISE, np.zeros(3), MagCalibration(), DECLINATION, require_mag=True)
    a.add_fix(GnssFix(0.0, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FIXED))
    return a


def _heading_error(q_true, x):
    return quat.log(quat.multiply(q_true, quat.conjugate(np.array(x[6:10]))))[2]


def test_wobble_is_waited_out_not_taken_as_gyro_bias_or_heading():
    rng = np.random.default_rng(3)
    q = quat.from_euler(np.array([0.05, -0.1, 1.2]))
    R = quat.to_matrix(q)
    bias = np.radians([0.3, -0.2, 0.1])
    a = _aligner()
    ready_at = None
    for k in range(1, int(1.5 * RATE)):
        t = k / RATE
        # One period of a 3 Hz, 10 deg/s pitch wobble (a hover handover), then still.
        moving = t < 1.0 / 3.0
        wobble = np.array([0.0, math.radians(10.0) * math.sin(2 * math.pi * 3 * t), 0.0]) if moving else np.zeros(3)
        a.add_imu(t, wobble + bias + rng.normal(0, 0.0175, 3), R.T @ [0, 0, GRAVITY] + rng.normal(0, 0.1, 3))
        if k % 40 == 0:  # every 0.1 s; at 0.1 and 0.2 s, in the wobble, 30 deg off
            off = quat.to_matrix(quat.exp(np.array([0.0, 0.0, 0.5]))) if t < 0.25 else np.eye(3)
            a.add_mag(t, (off @ R).T @ EARTH)
        if ready_at is None and a.ready():
            ready_at = t
            _, x, _ = a.solve()
    assert 0.75 <= ready_at <= 0.9  # about a full quiet window after the wobble ended
    # What is left of the wobble at the window's edge hides in the noise; within the prior.
    np.testing.assert_allclose(x[10:13], bias, atol=AlignmentConfig().sigma_gyro_bias)
    assert abs(math.degrees(_heading_error(q, x))) < 0.5  # noise-free mag at rest only


def test_heading_covariance_matches_its_error_and_shrinks_with_samples():
    rng = np.random.default_rng(5)
    q = quat.from_euler(np.array([0.1, 0.2, -2.0]))
    R = quat.to_matrix(q)
    z2, var = {1: [], 4: []}, {}
    for n_mag in (1, 4):
        for _ in range(60):
            ba = rng.normal(0, 0.2, 3)
            a = _aligner()
            for k in range(1, int(0.52 * RATE)):
                t = k / RATE
                a.add_imu(t, rng.normal(0, 0.0175, 3), R.T @ [0, 0, GRAVITY] + ba + rng.normal(0, 0.1, 3))
            for _ in range(n_mag):
                a.add_mag(t, R.T @ EARTH + rng.normal(0, NOISE.mag_sigma, 3))
            _, x, P = a.solve()
            z2[n_mag].append(_heading_error(q, x) ** 2 / P[5, 5])
            var[n_mag] = P[5, 5]
    for n_mag in (1, 4):
        assert 0.6 < np.mean(z2[n_mag]) < 1.5
    # Four samples: the heading noise share is a quarter, the tilt coupling stays.
    assert 0.25 * var[1] < var[4] < 0.5 * var[1]


@pytest.mark.parametrize("told", [True, False])
# Per sample: 20 deg/s gyro and 1 m/s² accel, thesis §5.6 levels; 1 rad/s, scenario 1's maximum.
@pytest.mark.parametrize("gyro_sigma,accel_sigma", [(math.radians(20.0), 1.0), (1.0, 0.1)])
def test_a_noisy_imu_rests_when_the_filter_is_told_its_noise(told, gyro_sigma, accel_sigma):
    noise = NoiseParams(gyro_noise=gyro_sigma / math.sqrt(RATE), accel_noise=accel_sigma / math.sqrt(RATE)) if told else NOISE
    a = Aligner(AlignmentConfig(), noise, np.zeros(3), MagCalibration(), DECLINATION, require_mag=False)
    a.add_fix(GnssFix(0.0, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FIXED))
    rng = np.random.default_rng(8)
    for k in range(1, int(RATE)):
        a.add_imu(k / RATE, rng.normal(0, gyro_sigma, 3), np.array([0, 0, GRAVITY]) + rng.normal(0, accel_sigma, 3))
    assert a.ready() == told
