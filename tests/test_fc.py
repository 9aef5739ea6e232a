"""Flight controller: hover, rate tracking, modes, offboard entry and loss failsafe, mixer."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator import quaternion as quat
from offboard.model import VehicleParams, allocation_matrix
from sitl import FcConfig, FcMode, SimConfig, SimVehicle, hover_throttle
from sitl.fc import _biquad, butterworth2, mix


def fly(vehicle: SimVehicle, rates, u: float, duration: float, dt: float = 0.01, ff=None):
    """Stream a constant setpoint at 1/dt; returns truth states after each step."""
    out = []
    t0 = vehicle.t
    for k in range(1, int(round(duration / dt)) + 1):
        vehicle.set_setpoint(np.asarray(rates, dtype=float), u, ff)
        vehicle.advance(t0 + k * dt)
        out.append(vehicle.truth())
    return out


# A curved motor turns command noise into a little extra mean thrust (Jensen), hence the
# looser bound there.
@pytest.mark.parametrize("curve,bound", [(0.0, 0.01), (0.4, 0.03)])
def test_hover_throttle_holds_altitude(curve, bound):
    config = SimConfig(fc=FcConfig(thrust_curve=curve))
    vehicle = SimVehicle(config, seed=1, position=(0.0, 0.0, 2.0))
    states = fly(vehicle, np.zeros(3), hover_throttle(config), 3.0)
    z = np.array([s.p[2] for s in states])
    assert np.max(np.abs(z - 2.0)) < bound
    assert not vehicle.crashed


def test_thrust_curve_mismatch_is_what_the_hover_throttle_sees():
    linear, curved = SimConfig(), SimConfig(fc=FcConfig(thrust_curve=0.4))
    assert hover_throttle(curved) > hover_throttle(linear)
    # The linear throttle on the curved motors is too weak: the vehicle sinks.
    vehicle = SimVehicle(curved, position=(0.0, 0.0, 5.0))
    states = fly(vehicle, np.zeros(3), hover_throttle(linear), 1.0)
    assert states[-1].p[2] < 4.5


def test_pure_yaw_rate_command_turns_at_commanded_rate_and_holds_altitude():
    config = SimConfig()
    vehicle = SimVehicle(config, seed=2, position=(0.0, 0.0, 3.0))
    rate = 2.0
    states = fly(vehicle, [0.0, 0.0, rate], hover_throttle(config), 2.0)
    w = np.array([s.omega for s in states])
    settled = w[30:]
    assert np.mean(settled[:, 2]) == pytest.approx(rate, rel=0.01)
    assert np.max(np.abs(settled[:, :2])) < 0.05
    yaw = np.unwrap(quat.yaw_of(np.array([s.q for s in states])))
    assert yaw[-1] - yaw[30] == pytest.approx(rate * (states[-1].t - states[30].t), rel=0.02)
    assert max(abs(s.p[2] - 3.0) for s in states) < 0.03


def step_response(axis: int, amp: float, config=SimConfig()):
    vehicle = SimVehicle(config, seed=3, position=(0.0, 0.0, 10.0))
    rates = np.zeros(3)
    rates[axis] = amp
    states = fly(vehicle, rates, hover_throttle(config), 0.3, dt=0.001)
    return np.array([s.t for s in states]), np.array([s.omega[axis] for s in states])


@pytest.mark.parametrize("axis,rise_max", [(0, 0.04), (1, 0.04), (2, 0.06)])
def test_rate_step_is_crisp_without_oscillation(axis, rise_max):
    amp = 3.0
    t, w = step_response(axis, amp)
    rise = t[np.argmax(w >= 0.9 * amp)] - t[np.argmax(w >= 0.1 * amp)]
    assert rise < rise_max
    assert w.max() < 1.05 * amp
    late = w[t > 0.15]
    assert np.all(np.abs(late - amp) < 0.03 * amp)


def test_angular_acceleration_feed_forward_reduces_ramp_lag():
    config = SimConfig()
    u = hover_throttle(config)
    errors = []
    for use_ff in (False, True):
        vehicle = SimVehicle(config, seed=4, position=(0.0, 0.0, 10.0))
        accel = 40.0
        err = []
        for k in range(1, 101):
            t = k * 0.001
            vehicle.set_setpoint(np.array([accel * t, 0.0, 0.0]), u, np.array([accel, 0.0, 0.0]) if use_ff else None)
            vehicle.advance(t)
            err.append(accel * t - vehicle.truth().omega[0])
        errors.append(np.mean(np.abs(err[50:])))
    # What ff leaves is the gyro low-pass' group delay (sqrt(2) / omega_c = 5.6 ms at 40 Hz):
    # the loop sees the rate that late, so the true rate runs ~0.22 rad/s ahead of the ramp.
    delay = np.sqrt(2.0) / (2.0 * np.pi * config.fc.gyro_cutoff_hz)
    assert errors[1] < 0.3 * errors[0]
    assert errors[1] < 1.1 * accel * delay


def test_gyro_low_pass_is_a_butterworth_of_the_configured_cutoff():
    fs, fc = 1000.0, 40.0
    c = butterworth2(fs, fc)
    assert c[0] + c[1] + c[2] == pytest.approx(1.0 + c[3] + c[4])  # unit gain at DC
    for f, gain in [(fc, 1.0 / np.sqrt(2.0)), (4.0, 1.0), (200.0, 0.04)]:
        z = np.zeros(2)
        t = np.arange(4000) / fs
        y = np.array([_biquad(c, z, x) for x in np.sin(2.0 * np.pi * f * t)])
        assert np.max(np.abs(y[2000:])) == pytest.approx(gain, rel=0.02 if gain > 0.1 else 0.3)
    np.testing.assert_array_equal(butterworth2(fs, 0.0), [1.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        FcConfig(gyro_cutoff_hz=600.0)


def hover_jitter(fc: FcConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """True body-rate and specific-force std (3,) each, and altitude change, of 2 s of hover."""
    config = SimConfig(fc=fc)
    vehicle = SimVehicle(config, seed=1, position=(0.0, 0.0, 10.0))
    states = fly(vehicle, np.zeros(3), hover_throttle(config), 2.0, dt=0.0025)[100:]
    w = np.array([s.omega for s in states])
    f = np.array([s.specific_force for s in states])
    return w.std(axis=0), f.std(axis=0), states[-1].p[2] - 10.0


def test_gyro_filters_keep_a_very_noisy_gyro_from_shaking_the_hover():
    """1.58 rad/s per 1 kHz sample: the FC's side of the thesis' 1 rad/s per 400 Hz sample."""
    noisy = dataclasses.replace(FcConfig(), gyro_noise=1.0 * np.sqrt(2.5))
    w, f, dz = hover_jitter(noisy)
    assert np.all(w < 0.6) and np.all(f < 0.2) and abs(dz) < 0.1
    # Unfiltered, the P and D terms turn the noise into torque: the mixer saturates and
    # the vehicle shakes and climbs.
    w, f, dz = hover_jitter(dataclasses.replace(noisy, gyro_cutoff_hz=0.0, d_cutoff_hz=0.0))
    assert np.max(w) > 1.0 and np.max(f) > 1.0 and dz > 1.0


def test_offboard_loss_triggers_failsafe_after_timeout_and_never_resumes():
    config = SimConfig(fc=FcConfig(offboard_loss_timeout=0.5))
    vehicle = SimVehicle(config, seed=5, position=(0.0, 0.0, 1.5))
    u = hover_throttle(config)
    fly(vehicle, np.zeros(3), u, 1.0)
    last = vehicle.t - 0.01  # setpoints were stamped before each advance
    vehicle.advance(last + 0.499)
    assert vehicle.fc.mode == FcMode.OFFBOARD and not vehicle.fc.failsafe
    vehicle.advance(last + 0.5)
    assert vehicle.fc.mode == FcMode.LAND and vehicle.fc.failsafe
    # A late setpoint stream does not bring offboard back by itself.
    states = fly(vehicle, [0.0, 0.0, 3.0], 0.9, 1.0)
    assert vehicle.fc.mode == FcMode.LAND
    vz = np.array([s.v[2] for s in states])
    assert np.mean(vz[-30:]) == pytest.approx(-config.fc.land_speed, abs=0.1)
    assert max(abs(s.omega[2]) for s in states[20:]) < 0.2  # the yaw command is ignored
    vehicle.advance(vehicle.t + 4.0)
    assert vehicle.world.on_ground and not vehicle.crashed
    assert not vehicle.fc.armed
    np.testing.assert_allclose(vehicle.truth().rotor_thrust, 0.0, atol=1e-3)


def tilt(q: np.ndarray) -> float:
    return float(np.arccos(np.clip(quat.to_matrix(q)[2, 2], -1.0, 1.0)))


def test_failsafe_levels_a_tilted_vehicle():
    config = SimConfig()
    vehicle = SimVehicle(config, seed=6, position=(0.0, 0.0, 20.0))
    fly(vehicle, [4.0, 0.0, 0.0], hover_throttle(config), 0.3)  # ~70 deg of roll
    assert tilt(vehicle.truth().q) > np.radians(45.0)
    vehicle.advance(vehicle.t + 2.0)
    assert vehicle.fc.failsafe
    assert tilt(vehicle.truth().q) < np.radians(3.0)


def test_offboard_entry_needs_a_living_setpoint_stream_then_takes_off():
    config = SimConfig(fc=FcConfig(offboard_entry_time=1.0))
    vehicle = SimVehicle(config, seed=7, hovering=False)
    fc = vehicle.fc
    assert not fc.armed and fc.request_offboard() is False
    assert fc.arm()
    u = hover_throttle(config) + 0.1
    fly(vehicle, np.zeros(3), 0.0, 0.6)
    assert fc.request_offboard() is False  # stream younger than the entry time
    fly(vehicle, np.zeros(3), 0.0, 0.5)
    assert fc.request_offboard() is True and fc.mode == FcMode.OFFBOARD
    assert vehicle.world.on_ground
    states = fly(vehicle, np.zeros(3), u, 1.0)
    assert states[-1].p[2] > 0.5 and not vehicle.crashed


def test_disarm_is_refused_in_flight_unless_forced_and_stops_the_motors():
    vehicle = SimVehicle(SimConfig(), position=(0.0, 0.0, 30.0))
    assert vehicle.fc.disarm() is False and vehicle.fc.armed
    assert vehicle.fc.disarm(force=True)
    vehicle.advance(0.3)  # 10 motor time constants
    assert np.all(vehicle.truth().rotor_thrust < 1e-3)
    assert vehicle.truth().v[2] < -2.0


def test_hold_on_the_ground_idles_without_winding_up():
    config = SimConfig()
    vehicle = SimVehicle(config, hovering=False)
    vehicle.fc.arm()
    vehicle.advance(2.0)
    assert vehicle.world.on_ground
    np.testing.assert_allclose(vehicle.truth().rotor_thrust, config.vehicle.rotor_thrust_min, atol=1e-9)
    np.testing.assert_allclose(vehicle.fc.state[0:3], 0.0)


def test_mixer_keeps_roll_pitch_gives_up_yaw_and_shifts_collective():
    params = VehicleParams()
    A = allocation_matrix(params)
    B = np.linalg.inv(A)
    fmin, fmax = params.rotor_thrust_min, params.rotor_thrust_max
    f, sat = np.zeros(4), np.zeros(3)
    # Near full collective with a strong roll and a strong yaw request.
    tx, ty, tz = 0.5, -0.2, 0.8
    mix(31.0, tx, ty, tz, B, fmin, fmax, f, sat)
    wrench = A @ f
    assert np.all(f >= fmin - 1e-12) and np.all(f <= fmax + 1e-12)
    np.testing.assert_allclose(wrench[1:3], [tx, ty], atol=1e-12)
    assert 0.0 <= wrench[3] < tz and sat[2] == 1.0 and sat[0] == 0.0
    assert wrench[0] < 31.0  # collective gave way to keep roll/pitch
    # Zero throttle: airmode raises collective so the roll torque still exists.
    mix(0.0, 0.3, 0.0, 0.0, B, fmin, fmax, f, sat)
    np.testing.assert_allclose((A @ f)[1], 0.3, atol=1e-12)
    assert np.all(f >= fmin - 1e-12)
    # Unsaturated: exact inverse.
    mix(10.0, 0.05, 0.02, 0.01, B, fmin, fmax, f, sat)
    np.testing.assert_allclose(A @ f, [10.0, 0.05, 0.02, 0.01], atol=1e-12)
    assert not sat.any()


def test_saturated_flight_keeps_roll_authority():
    """A roll flip at full throttle: the rate still tracks, yaw is what gives way."""
    config = SimConfig()
    vehicle = SimVehicle(config, seed=8, position=(0.0, 0.0, 30.0))
    states = fly(vehicle, [8.0, 0.0, 6.0], 1.0, 0.3, dt=0.002)
    w = np.array([s.omega for s in states])
    assert np.mean(w[60:, 0]) == pytest.approx(8.0, rel=0.05)
    assert np.mean(w[60:, 2]) < 6.0


def test_fc_at_400_hz_is_still_stable():
    config = SimConfig(fc=dataclasses.replace(FcConfig(), rate_hz=400.0))
    t, w = step_response(0, 3.0, config)
    assert w.max() < 1.1 * 3.0 and np.all(np.abs(w[t > 0.15] - 3.0) < 0.1)


def test_rate_lag_profile_reproduces_px4s_measured_lag():
    """PX4 SITL + SIH lags commanded rates by ~90 ms (roll, pitch) and ~190 ms (yaw); the
    profile in config/fc_px4.toml must show that to the identification, the default FC its
    own fast response."""
    from offboard.rate_model import identify_rates
    from sitl import rate_identification_flight

    lagged = identify_rates(*rate_identification_flight(SimConfig(fc=FcConfig(rate_lag=(0.1, 0.1, 0.2))))).time_constant
    assert np.all((lagged[:2] > 0.08) & (lagged[:2] < 0.10)) and 0.17 < lagged[2] < 0.21
    fast = identify_rates(*rate_identification_flight(SimConfig())).time_constant
    assert np.all(fast < 0.035)
