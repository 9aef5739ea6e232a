"""Sensor models: noise statistics, rates, latency, geodesy path, magnetic field, seeding."""
from __future__ import annotations

import numpy as np
import pytest

from estimator import AttitudeSample, FixQuality, GnssFix, ImuSample, MagSample
from estimator import quaternion as quat
from offboard.model import GRAVITY
from sitl import (
    AttitudeConfig, GnssConfig, ImuConfig, ImuSensor, MagConfig, SimConfig, SimVehicle, hover_throttle,
)
from sitl.world import ROW_SIZE


def by_type(deliveries, kind):
    return [(a, m) for a, m in deliveries if isinstance(m, kind)]


def rel_sigma_tolerance(n: int) -> float:
    """Four standard errors of a sample standard deviation."""
    return 4.0 / np.sqrt(2.0 * n)


@pytest.fixture(scope="module")
def resting():
    """20 s on the ground, disarmed, no bias walk, fast GNSS so statistics are tight."""
    config = SimConfig(
        imu=ImuConfig(gyro_bias_walk=0.0, accel_bias_walk=0.0),
        gnss=GnssConfig(rate_hz=50.0, lever_arm=(0.1, 0.0, 0.05)),
        mag=MagConfig(rate_hz=50.0),
    )
    vehicle = SimVehicle(config, seed=11, position=(2.0, -3.0, 0.0), yaw=np.pi / 2, hovering=False)
    return config, vehicle, vehicle.advance(20.0)


def test_imu_at_rest_reads_plus_g_with_configured_noise(resting):
    config, _, out = resting
    imu = [m for _, m in by_type(out, ImuSample)]
    assert len(imu) == 20 * 400
    gyro = np.array([m.gyro for m in imu])
    accel = np.array([m.accel for m in imu])
    tol = rel_sigma_tolerance(len(imu))
    np.testing.assert_allclose(gyro.std(axis=0), config.imu.gyro_noise, rtol=tol)
    np.testing.assert_allclose(accel.std(axis=0), config.imu.accel_noise, rtol=tol)
    np.testing.assert_allclose(accel.mean(axis=0), [0.0, 0.0, GRAVITY], atol=4 * 0.1 / np.sqrt(len(imu)))
    np.testing.assert_allclose(gyro.mean(axis=0), 0.0, atol=4 * config.imu.gyro_noise / np.sqrt(len(imu)))


def test_imu_while_hovering_reads_plus_g_on_body_z():
    config = SimConfig()
    vehicle = SimVehicle(config, seed=12, position=(0.0, 0.0, 3.0), yaw=0.3)
    imu = []
    for k in range(1, 201):
        vehicle.set_setpoint(np.zeros(3), hover_throttle(config))
        imu += [m for _, m in by_type(vehicle.advance(k * 0.01), ImuSample)]
    accel = np.array([m.accel for m in imu])
    np.testing.assert_allclose(accel.mean(axis=0), [0.0, 0.0, GRAVITY], atol=0.02)


def test_imu_bias_random_walk_grows_with_sqrt_time():
    config = ImuConfig(gyro_noise=0.0, accel_noise=0.0, gyro_bias_walk=0.01, accel_bias_walk=0.1)
    sensor = ImuSensor(config, np.random.default_rng(0))
    n = 40000
    rows = np.zeros((n, ROW_SIZE))
    samples = sensor.measure(np.arange(1, n + 1) / config.rate_hz, rows)
    gyro = np.array([m.gyro for m in samples])
    steps = np.diff(gyro, axis=0)
    expected = config.gyro_bias_walk / np.sqrt(config.rate_hz)
    np.testing.assert_allclose(steps.std(axis=0), expected, rtol=rel_sigma_tolerance(n))
    accel_steps = np.diff(np.array([m.accel for m in samples]), axis=0)
    np.testing.assert_allclose(accel_steps.std(axis=0), 0.1 / np.sqrt(config.rate_hz), rtol=rel_sigma_tolerance(n))


def test_imu_saturates_at_its_range():
    config = ImuConfig(gyro_noise=0.0, accel_noise=0.0, gyro_bias_walk=0.0, accel_bias_walk=0.0)
    rows = np.zeros((1, ROW_SIZE))
    rows[0, 10:13] = [100.0, -100.0, 1.0]
    rows[0, 20:23] = [0.0, 0.0, 300.0]
    m = ImuSensor(config, np.random.default_rng(0)).measure(np.array([0.1]), rows)[0]
    np.testing.assert_allclose(m.gyro, [config.gyro_range, -config.gyro_range, 1.0])
    assert m.accel[2] == pytest.approx(16.0 * GRAVITY)


def test_gnss_rate_noise_lever_arm_and_geodetic_path(resting):
    config, vehicle, out = resting
    fixes = [m for _, m in by_type(out, GnssFix)]
    assert len(fixes) == 20 * 50
    t = np.array([m.t for m in fixes])
    np.testing.assert_allclose(np.diff(t), 1.0 / 50.0, atol=1e-9)
    pos = np.array([m.position for m in fixes])
    # yaw 90 deg: body x points north, so the forward lever arm is +north in ENU.
    antenna = np.array([2.0, -3.0 + 0.1, 0.05])
    np.testing.assert_allclose(pos.mean(axis=0), antenna, atol=4 * 0.01 / np.sqrt(len(fixes)))
    np.testing.assert_allclose(pos.std(axis=0), config.gnss.noise, rtol=rel_sigma_tolerance(len(fixes)))
    frame = vehicle.gnss.frame
    np.testing.assert_allclose(frame.to_enu(np.array([m.lla for m in fixes])), pos, atol=1e-6)
    assert np.degrees(fixes[0].lla[0]) == pytest.approx(47.3977, abs=1e-3)
    assert np.all(np.array([m.sigma for m in fixes]) == 0.01)
    assert all(m.fix_quality == FixQuality.RTK_FIXED for m in fixes)
    vel = np.array([m.velocity for m in fixes])
    assert vel.shape == (len(fixes), 2)
    np.testing.assert_allclose(vel.std(axis=0), config.gnss.velocity_noise, rtol=rel_sigma_tolerance(len(fixes)))


def test_gnss_latency_delivers_at_validity_plus_latency_at_5_hz():
    config = SimConfig(gnss=GnssConfig(latency=0.4))
    vehicle = SimVehicle(config, seed=13, position=(0.0, 0.0, 2.0))
    got = []
    prev = 0.0
    for k in range(1, 301):
        vehicle.set_setpoint(np.zeros(3), hover_throttle(config))
        out = vehicle.advance(k * 0.01)
        assert all(prev < a <= k * 0.01 + 1e-9 for a, _ in out)
        assert [a for a, _ in out] == sorted(a for a, _ in out)
        prev = k * 0.01
        got += by_type(out, GnssFix)
    arrivals = np.array([a for a, _ in got])
    valid = np.array([m.t for _, m in got])
    np.testing.assert_allclose(arrivals - valid, 0.4, atol=1e-9)
    np.testing.assert_allclose(valid, np.arange(1, len(got) + 1) * 0.2, atol=1e-9)
    assert len(got) == int((3.0 - 0.4) / 0.2 + 1e-9)
    # Each fix shows where the antenna was at its time of validity, not at arrival.
    assert got[-1][1].t == pytest.approx(2.6)


def test_mag_period_direction_and_distortion(resting):
    config, _, out = resting
    mags = [m for _, m in by_type(out, MagSample)]
    assert len(mags) == 1000
    field = np.array([m.field for m in mags]).mean(axis=0)
    # Body at yaw 90 deg (x north, y west): rotate back to ENU before reading the angles.
    enu = quat.rotate(quat.from_euler([0.0, 0.0, np.pi / 2]), field)
    inclination = np.arctan2(-enu[2], np.hypot(enu[0], enu[1]))
    declination = np.arctan2(enu[0], enu[1])
    assert np.degrees(inclination) == pytest.approx(63.0, abs=0.5)
    assert np.degrees(declination) == pytest.approx(2.5, abs=0.5)
    assert np.linalg.norm(field) == pytest.approx(1.0, abs=0.01)
    noise = np.array([m.field for m in mags]).std(axis=0)
    np.testing.assert_allclose(noise, 0.05, rtol=rel_sigma_tolerance(len(mags)))

    slow = SimVehicle(SimConfig(), seed=1, hovering=False).advance(4.45)
    t = [m.t for _, m in by_type(slow, MagSample)]
    np.testing.assert_allclose(t, 0.44 * np.arange(1, 11), atol=1e-9)


def test_mag_hard_and_soft_iron_distortion():
    soft = ((1.2, 0.1, 0.0), (0.0, 0.9, 0.05), (0.0, 0.0, 1.1))
    hard = (0.3, -0.2, 0.1)
    config = SimConfig(mag=MagConfig(rate_hz=50.0, soft_iron=soft, hard_iron=hard, noise=0.0))
    vehicle = SimVehicle(config, seed=14, hovering=False, yaw=0.4)
    m = by_type(vehicle.advance(0.1), MagSample)[0][1]
    body = quat.rotate_inverse(quat.from_euler([0.0, 0.0, 0.4]), config.mag.earth_field)
    np.testing.assert_allclose(m.field, np.array(soft) @ body + np.array(hard), atol=1e-12)


def test_attitude_noise_and_rate(resting):
    config, _, out = resting
    att = [m for _, m in by_type(out, AttitudeSample)]
    assert len(att) == 20 * 100
    truth = quat.from_euler([0.0, 0.0, np.pi / 2])
    err = quat.log(quat.multiply(np.array([m.q for m in att]), quat.conjugate(truth)))
    np.testing.assert_allclose(err.std(axis=0), config.attitude.noise, rtol=rel_sigma_tolerance(len(att)))
    assert att[0].sigma_rad == pytest.approx(config.attitude.noise)


def test_attitude_drift_is_slow_and_has_its_configured_size():
    config = SimConfig(attitude=AttitudeConfig(noise=0.0, drift=np.radians(2.0), drift_time_constant=0.5))
    out = SimVehicle(config, seed=15, hovering=False).advance(60.0)
    q = np.array([m.q for _, m in by_type(out, AttitudeSample)])
    err = quat.log(q)
    np.testing.assert_allclose(err.std(axis=0), np.radians(2.0), rtol=0.15)
    # Correlated: consecutive samples (10 ms apart, tau 0.5 s) barely differ.
    assert np.diff(err, axis=0).std() < 0.25 * err.std()


def run_seed(seed: int):
    config = SimConfig()
    vehicle = SimVehicle(config, seed=seed, position=(0.0, 0.0, 2.0))
    out = []
    for k in range(1, 101):
        vehicle.set_setpoint(np.array([0.1, 0.0, 0.2]), hover_throttle(config))
        out += vehicle.advance(k * 0.01)
    return out, vehicle.truth()


def test_same_seed_reproduces_everything_and_other_seeds_differ():
    a, ta = run_seed(3)
    b, tb = run_seed(3)
    c, tc = run_seed(4)
    assert len(a) == len(b)
    for (xa, ma), (xb, mb) in zip(a, b):
        assert xa == xb and type(ma) is type(mb)
        for name in ("gyro", "accel", "q", "position", "field"):
            if hasattr(ma, name):
                np.testing.assert_array_equal(getattr(ma, name), getattr(mb, name))
    np.testing.assert_array_equal(ta.p, tb.p)
    assert not np.array_equal(a[0][1].gyro, c[0][1].gyro)
    assert not np.array_equal(ta.p, tc.p)
