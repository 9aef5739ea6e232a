"""Quaternion, geodesy, metrics and thrust-model behaviour the rest of the system relies on."""
import numpy as np
import pytest

from estimator import LocalFrame
from estimator import quaternion as quat
from estimator.geodesy import ecef_to_geodetic, geodetic_to_ecef
from offboard.thrust_model import ThrustModel
from sitl.metrics import attitude_errors, position_errors

rng = np.random.default_rng(1)


def random_quats(n):
    return quat.normalize(rng.standard_normal((n, 4)))


def test_rotation_matrix_and_quaternion_agree():
    q = random_quats(200)
    v = rng.standard_normal((200, 3))
    R = quat.to_matrix(q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, v), quat.rotate(q, v), atol=1e-12)
    np.testing.assert_allclose(quat.from_matrix(R), q, atol=1e-12)
    np.testing.assert_allclose(quat.rotate_inverse(q, quat.rotate(q, v)), v, atol=1e-12)


def test_product_composes_rotations():
    a, b = random_quats(50), random_quats(50)
    v = rng.standard_normal((50, 3))
    np.testing.assert_allclose(quat.rotate(quat.multiply(a, b), v), quat.rotate(a, quat.rotate(b, v)), atol=1e-12)


def test_exp_log_roundtrip_including_small_and_pi_angles():
    axis = rng.standard_normal((100, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-6, 97), [0.0, 1e-9, np.pi - 1e-7]])
    rv = axis * angles[:, None]
    np.testing.assert_allclose(quat.log(quat.exp(rv)), rv, atol=1e-7)
    np.testing.assert_allclose(quat.angle_between(quat.IDENTITY, quat.exp(rv)), angles, atol=1e-7)


def test_euler_roundtrip_away_from_gimbal_lock():
    e = np.stack([rng.uniform(-3, 3, 100), rng.uniform(-1.5, 1.5, 100), rng.uniform(-3, 3, 100)], -1)
    np.testing.assert_allclose(quat.to_euler(quat.from_euler(e)), e, atol=1e-9)


def test_wgs84_roundtrip_and_known_point():
    lla = np.stack([np.radians(rng.uniform(-89, 89, 50)), np.radians(rng.uniform(-180, 180, 50)), rng.uniform(-100, 9000, 50)], -1)
    np.testing.assert_allclose(ecef_to_geodetic(geodetic_to_ecef(lla)), lla, atol=1e-9)
    # Equator/prime meridian lies one semi-major axis from the centre.
    np.testing.assert_allclose(geodetic_to_ecef(np.array([0.0, 0.0, 0.0])), [6378137.0, 0, 0], atol=1e-6)


def test_local_enu_is_exact_not_spherical():
    frame = LocalFrame.from_degrees(47.3977, 8.5456, 488.0)
    enu = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 1000.0, 0.0], [350.0, -420.0, 35.0]])
    np.testing.assert_allclose(frame.to_enu(frame.to_geodetic(enu)), enu, atol=1e-6)
    # 1 km north: the WGS-84 meridian radius at 47.4° (~6.367e6 m) fixes the latitude change.
    north = frame.to_geodetic(np.array([0.0, 1000.0, 0.0]))
    e2 = 6.69437999014e-3
    m = 6378137.0 * (1 - e2) / (1 - e2 * np.sin(frame.lat) ** 2) ** 1.5
    assert north[0] - frame.lat == pytest.approx(1000.0 / m, rel=1e-4)


def test_metrics_totals_follow_thesis_definition():
    e = np.array([[0.01, 0.02, 0.03]] * 10)
    m = position_errors(e, np.zeros_like(e), "tracking")
    assert m["tracking_x_rmse_m"] == pytest.approx(0.01)
    assert m["tracking_position_rmse_m"] == pytest.approx(np.sqrt((1 + 4 + 9) / 3) * 0.01)
    assert m["tracking_position3d_rmse_m"] == pytest.approx(np.sqrt(14) * 0.01)


def test_attitude_metrics_well_defined_near_90_deg_pitch():
    truth = quat.from_euler(np.array([[0.0, np.radians(89.9), 0.3]] * 5))
    est = quat.multiply(quat.exp(np.array([0.0, 0.0, np.radians(1.0)])), truth)
    m = attitude_errors(est, truth, "estimation")
    assert m["estimation_yaw_rmse_deg"] == pytest.approx(1.0, abs=1e-6)
    assert m["estimation_roll_rmse_deg"] < 1e-6
    assert m["estimation_attitude_geodesic_rmse_deg"] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("curve", [0.0, 0.3, 0.8])
def test_thrust_model_inverse_and_identification(curve):
    model = ThrustModel(thrust_max=34.0, curve=curve)
    u = np.linspace(0.05, 1.0, 30)
    np.testing.assert_allclose(model.normalized(model.thrust(u)), u, atol=1e-12)
    fit = ThrustModel.identify(u, model.thrust(u) + rng.normal(0, 0.01, u.size))
    assert fit.thrust_max == pytest.approx(34.0, rel=2e-3)
    assert fit.curve == pytest.approx(curve, abs=5e-3)
    assert model.normalized(1e6) == 1.0 and model.normalized(-5.0) == 0.0
