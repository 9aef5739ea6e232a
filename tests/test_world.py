"""Rigid-body world physics: gravity, drag, hover balance, motor lag, Euler term, ground."""
from __future__ import annotations

import numpy as np
import pytest

from estimator import quaternion as quat
from offboard.model import VehicleParams, allocation_matrix
from sitl import GroundConfig, World

G = VehicleParams().gravity


def hover_rotors(params: VehicleParams) -> np.ndarray:
    return np.linalg.solve(allocation_matrix(params), [params.hover_thrust, 0.0, 0.0, 0.0])


def test_free_fall_without_drag_is_half_g_t_squared():
    world = World(VehicleParams(rotor_drag=(0.0, 0.0, 0.0)))
    world.reset(position=(1.0, 2.0, 100.0))
    world.run(np.zeros(4), 2.0)
    np.testing.assert_allclose(world.state[0:3], [1.0, 2.0, 100.0 - 0.5 * G * 4.0], atol=1e-9)
    np.testing.assert_allclose(world.state[3:6], [0.0, 0.0, -2.0 * G], atol=1e-9)
    a, sf = world.accelerations()
    np.testing.assert_allclose(a, [0.0, 0.0, -G], atol=1e-12)
    np.testing.assert_allclose(sf, 0.0, atol=1e-12)


def test_free_fall_with_rotor_drag_follows_exponential_terminal_velocity():
    params = VehicleParams()
    d = params.rotor_drag[2]
    world = World(params)
    world.reset(position=(0.0, 0.0, 100.0))
    t = 2.0
    world.run(np.zeros(4), t)
    # Level body: z drag only, v' = -g - d v.
    v = -(G / d) * (1.0 - np.exp(-d * t))
    z = 100.0 - (G / d) * t + (G / d**2) * (1.0 - np.exp(-d * t))
    assert world.state[5] == pytest.approx(v, abs=1e-9)
    assert world.state[2] == pytest.approx(z, abs=1e-9)


def test_hover_thrust_balances_weight_and_accelerometer_reads_plus_g():
    params = VehicleParams()
    world = World(params)
    f = hover_rotors(params)
    world.reset(position=(0.0, 0.0, 5.0), yaw=0.7, rotor_thrust=f)
    world.run(f, 3.0)
    np.testing.assert_allclose(world.state[0:3], [0.0, 0.0, 5.0], atol=1e-9)
    a, sf = world.accelerations()
    np.testing.assert_allclose(a, 0.0, atol=1e-9)
    np.testing.assert_allclose(sf, [0.0, 0.0, G], atol=1e-9)


def test_resting_on_ground_no_sinking_and_accelerometer_reads_plus_g():
    world = World(VehicleParams())
    world.reset(position=(3.0, 4.0, 0.0), yaw=1.0)
    world.run(np.full(4, 1.0), 2.0)  # spinning but well below weight
    assert world.on_ground and not world.crashed
    np.testing.assert_allclose(world.state[0:3], [3.0, 4.0, 0.0], atol=0.0)
    np.testing.assert_allclose(world.state[3:6], 0.0, atol=0.0)
    a, sf = world.accelerations()
    np.testing.assert_allclose(a, 0.0)
    np.testing.assert_allclose(sf, [0.0, 0.0, G], atol=1e-12)


def test_motor_lag_reaches_63_percent_at_time_constant():
    params = VehicleParams(motor_time_constant=0.03)
    world = World(params, rate_hz=1000.0)
    f0 = hover_rotors(params)
    world.reset(position=(0.0, 0.0, 50.0), rotor_thrust=f0)
    f1 = f0 + 1.0
    world.run(f1, 0.03)
    frac = (world.state[13:17] - f0) / (f1 - f0)
    np.testing.assert_allclose(frac, 1.0 - np.exp(-1.0), atol=1e-6)
    world.run(f1, 0.12)  # 5 tau in total
    np.testing.assert_allclose((world.state[13:17] - f0) / 1.0, 1.0 - np.exp(-5.0), atol=1e-6)


def test_more_thrust_on_left_rotors_rolls_right_side_down():
    params = VehicleParams()
    world = World(params)
    f = hover_rotors(params) + np.array([0.0, 0.2, 0.2, 0.0])  # rotors 2, 3 are on the left
    world.reset(position=(0.0, 0.0, 10.0), rotor_thrust=f)
    world.run(f, 0.01)
    assert world.state[10] > 0.0
    assert abs(world.state[11]) < 1e-9 and abs(world.state[12]) < 1e-9


def test_torque_free_tumble_conserves_world_angular_momentum():
    # Only the correct sign of the omega x J omega term keeps R J omega constant.
    params = VehicleParams(rotor_drag=(0.0, 0.0, 0.0))
    world = World(params, rate_hz=2000.0)
    omega0 = np.array([3.0, -1.0, 8.0])
    world.reset(position=(0.0, 0.0, 1000.0), omega=omega0)
    J = np.array(params.inertia)
    L0 = J * omega0
    world.run(np.zeros(4), 2.0)
    L = quat.rotate(world.state[6:10], J * world.state[10:13])
    np.testing.assert_allclose(L, L0, atol=1e-7)
    assert not np.allclose(world.state[10:13], omega0, atol=0.1)  # it did precess


def test_hard_landing_crashes_and_stays_crashed():
    params = VehicleParams()
    world = World(params)
    world.reset(position=(0.0, 0.0, 1.0))  # ~4.4 m/s at impact
    world.run(np.zeros(4), 1.0)
    assert world.crashed and world.on_ground
    world.run(np.full(4, params.rotor_thrust_max), 1.0)
    assert world.crashed and world.state[2] == 0.0


def test_soft_landing_rests_and_can_take_off_again():
    params = VehicleParams()
    world = World(params)
    world.reset(position=(0.0, 0.0, 0.02), velocity=(0.0, 0.0, -0.5))
    world.run(hover_rotors(params) * 0.9, 0.5)
    assert world.on_ground and not world.crashed
    assert world.state[2] == 0.0
    world.run(hover_rotors(params) * 1.2, 0.5)
    assert not world.on_ground and world.state[2] > 0.05


def test_tilted_touchdown_is_a_crash_even_when_slow():
    params = VehicleParams()
    world = World(params, GroundConfig(crash_tilt=np.radians(35.0)))
    world.reset(position=(0.0, 0.0, 0.01), velocity=(0.0, 0.0, -0.3), q=quat.from_euler([np.radians(60.0), 0.0, 0.0]))
    world.run(np.zeros(4), 0.2)
    assert world.crashed
