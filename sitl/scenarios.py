"""Scripted calibration scenarios: the magnetometer dance (no flight) and the thrust
identification flight.

The dance is kinematic: the vehicle is turned by hand (or on a gimbal) through a spin about
world up, a slower tumble about body x and a slower roll about body y, at incommensurate
rates, so that the field seen in the body sweeps the whole sphere — what an ellipsoid fit
needs (with one body axis only ever tumbled, the field's component along it would stay
below cos(inclination)). The magnetometer samples it at its own rate with its configured
noise and hard/soft iron.

The thrust identification flight: hovering, the vehicle flies vertical acceleration pulses
of growing amplitude (thrust from ~1/3 g to 3 g) with zero body rates, held there by a
vertical position/velocity loop on the truth state that maps thrust to the setpoint with
the configured (prior, possibly wrong) thrust model — the feedback keeps it airborne and in
place whatever the prior's error. It logs the normalised setpoint and the IMU's specific
force along body z for ``offboard.thrust_model.identify_thrust``.
"""
from __future__ import annotations

import numpy as np

from estimator import quaternion as quat
from estimator.magcal import MagCalibration
from estimator.measurements import ImuSample, MagSample
from offboard.model import GRAVITY
from offboard.thrust_model import ThrustModel

from .sensors import MagConfig, MagSensor
from .vehicle import SimConfig, SimVehicle, hover_throttle
from .world import Q, ROW_SIZE

DANCE_PERIODS_S = (7.0, 17.0, 29.0)
"""Periods of the spin (world z), tumble (body x) and roll (body y): slow enough to do by
hand, mutually prime so that 60 s at 2.3 Hz visits 31 of 32 direction bins."""


def dance_attitudes(t: np.ndarray) -> np.ndarray:
    """Body -> world quaternions (n, 4) of the dance at times ``t`` (n,)."""
    z = np.zeros_like(t)
    spin, tumble, roll = (2.0 * np.pi / period * t for period in DANCE_PERIODS_S)
    q = quat.multiply(quat.exp(np.stack([z, z, spin], axis=-1)), quat.exp(np.stack([tumble, z, z], axis=-1)))
    return quat.multiply(q, quat.exp(np.stack([z, roll, z], axis=-1)))


def calibration_dance(mag: MagConfig, seed: int = 0, duration_s: float = 60.0) -> list[MagSample]:
    """Magnetometer samples over ``duration_s`` of the dance, at the sensor's rate."""
    sensor = MagSensor(mag, np.random.default_rng(seed))
    t = np.arange(1, int(duration_s * mag.rate_hz) + 1) / mag.rate_hz
    rows = np.zeros((len(t), ROW_SIZE))
    rows[:, Q] = dance_attitudes(t)
    return sensor.measure(t, rows)


def heading_errors(mag: MagConfig, calibration: MagCalibration, n: int = 360) -> np.ndarray:
    """Heading error (rad, (n,)) of the noise-free distorted sensor, level, through a full
    turn, after ``calibration``: what the distortion left uncorrected costs in yaw."""
    yaw = 2.0 * np.pi * np.arange(n) / n
    z = np.zeros(n)
    q = quat.exp(np.stack([z, z, yaw], axis=-1))
    field_w = np.broadcast_to(mag.earth_field, (n, 3))
    raw = quat.rotate_inverse(q, field_w) @ np.array(mag.soft_iron).T + np.array(mag.hard_iron)
    m = quat.rotate(q, calibration.apply(raw))
    return quat.wrap_angle(np.arctan2(m[:, 1], m[:, 0]) - np.arctan2(field_w[:, 1], field_w[:, 0]))


def vertical_pulses(cycles: int, period_s: float, peak_accel: float, rate_hz: float) -> np.ndarray:
    """Vertical acceleration reference (m/s², one value per control tick): per cycle a pulse
    of +A for a quarter period and -A/3 for the rest, A rising linearly to ``peak_accel``
    so the setpoint visits many levels. Every cycle ends at rest; odd cycles run reversed
    (the slow descent first) so the altitude comes back, and the rotor drag a vertical
    speed adds at a given thrust is of opposite sign in the two halves and largely cancels
    in the fit."""
    n = int(round(period_s * rate_hz))
    up = n // 4
    shape = np.full(n, -up / (n - up))
    shape[:up] = 1.0
    amplitude = peak_accel * np.arange(1, cycles + 1) / cycles
    return np.concatenate([a * (shape if j % 2 == 0 else shape[::-1]) for j, a in enumerate(amplitude)])


def thrust_identification_flight(
    sim: SimConfig, seed: int = 0, *, prior: ThrustModel, mass: float, cycles: int = 12, period_s: float = 0.4,
    peak_accel: float = 2.0 * GRAVITY, altitude_m: float = 3.0, lead_in_s: float = 0.5,
    control_rate_hz: float = 100.0, gains: tuple[float, float] = (4.0, 4.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Fly the pulses (see module docstring) and return, per IMU sample, the normalised
    thrust setpoint in effect over the interval ending there and the measured specific
    force along body z (m/s²): a time series every ``1 / sim.imu.rate_hz`` s.

    ``prior``/``mass``: what the pilot believes (configured thrust model and mass); the
    loop turns ``mass (g + a_ref + kp e_z + kd e_v)`` into a setpoint with them. The rotors
    lag the setpoint by the motor time constant: fit with ``identify_thrust(...,
    motor_time_constant=...)``. Rotor drag stays small: vertical speed peaks at
    ``peak_accel * period_s / 4`` (2 m/s by default, ``d_z v`` = 0.2 m/s² with the default
    drag, against 3-29 m/s² of specific force).
    """
    ratio = sim.imu.rate_hz / control_rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError("the IMU rate must be a multiple of the control rate (setpoint held between samples)")
    accel_ref = np.concatenate([np.zeros(int(round(lead_in_s * control_rate_hz))),
                                vertical_pulses(cycles, period_s, peak_accel, control_rate_hz)])
    dt = 1.0 / control_rate_hz
    v_ref = np.cumsum(accel_ref) * dt
    z_ref = altitude_m + np.cumsum(v_ref) * dt
    kp, kd = gains
    vehicle = SimVehicle(sim, seed=seed, position=(0.0, 0.0, altitude_m), hovering=True)
    u_cmd = np.empty(len(accel_ref))
    imu: list[ImuSample] = []
    for k, a in enumerate(accel_ref):
        x = vehicle.truth()
        a_des = a + kp * (z_ref[k] - x.p[2]) + kd * (v_ref[k] - x.v[2])
        u_cmd[k] = prior.normalized(max(mass * (GRAVITY + a_des), 0.0))
        vehicle.set_setpoint(np.zeros(3), u_cmd[k])
        imu.extend(m for _, m in vehicle.advance((k + 1) * dt) if isinstance(m, ImuSample))
        if vehicle.crashed:
            raise RuntimeError(f"thrust identification flight crashed at t = {vehicle.t:.2f} s")
    t = np.array([m.t for m in imu])
    tick = np.ceil(t * control_rate_hz - 1e-6).astype(int) - 1
    keep = tick >= 0
    return u_cmd[tick[keep]], np.array([m.accel[2] for m in imu])[keep]


def rate_doublets(rate_hz: float, amplitudes: tuple[float, float, float] = (2.0, 2.0, 1.5),
                  pulse_s: float = 0.2, rest_s: float = 0.4, repeats: int = 2) -> np.ndarray:
    """Body-rate excitation (n, 3) rad/s, one row per control tick: per axis in turn,
    ``repeats`` doublets +A, −A, −A, +A of ``pulse_s`` each, then ``rest_s`` at zero: the
    angle comes back to where it started after each one, so the vehicle stays near level."""
    n, rest = int(round(pulse_s * rate_hz)), int(round(rest_s * rate_hz))
    shape = np.concatenate([np.ones(n), -np.ones(2 * n), np.ones(n), np.zeros(rest)])
    rows = []
    for axis, a in enumerate(amplitudes):
        block = np.zeros((repeats * len(shape), 3))
        block[:, axis] = a * np.tile(shape, repeats)
        rows.append(block)
    return np.vstack([np.zeros((rest, 3)), *rows])


def rate_identification_flight(sim: SimConfig, seed: int = 0, *, altitude_m: float = 10.0,
                               control_rate_hz: float = 100.0, level_gain: float = 2.0,
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fly ``rate_doublets`` from a hover on the simulated FC (its ``rate_lag`` profile
    included) and return ``(t_cmd, commanded (m, 3), t_imu, gyro (n, 3))`` for
    ``offboard.rate_model.identify_rates``. A weak levelling term on the truth attitude and
    a thrust that holds the weight at the current tilt keep the vehicle in the air; the
    commanded rates logged are what was sent, levelling included."""
    hover = hover_throttle(sim)
    doublets = rate_doublets(control_rate_hz)
    vehicle = SimVehicle(sim, seed=seed, position=(0.0, 0.0, altitude_m), hovering=True)
    dt = 1.0 / control_rate_hz
    commanded = np.empty_like(doublets)
    imu: list[ImuSample] = []
    for k, rates in enumerate(doublets):
        x = vehicle.truth()
        up_body = quat.rotate_inverse(x.q, np.array([0.0, 0.0, 1.0]))
        # Rotate body z towards world up (small-angle roll/pitch error in the body frame).
        commanded[k] = rates + level_gain * np.array([-up_body[1], up_body[0], 0.0])
        u = hover / max(up_body[2], 0.7) + 0.05 * (altitude_m - x.p[2]) - 0.05 * x.v[2]
        vehicle.set_setpoint(commanded[k], float(np.clip(u, 0.0, 1.0)))
        imu.extend(m for _, m in vehicle.advance((k + 1) * dt) if isinstance(m, ImuSample))
        if vehicle.crashed:
            raise RuntimeError(f"rate identification flight crashed at t = {vehicle.t:.2f} s")
    return (np.arange(len(doublets)) * dt, commanded, np.array([m.t for m in imu]),
            np.array([m.gyro for m in imu]))
