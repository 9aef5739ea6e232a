"""Scripted scenarios that need no flight: the magnetometer calibration dance.

The dance is kinematic: the vehicle is turned by hand (or on a gimbal) through a spin about
world up, a slower tumble about body x and a slower roll about body y, at incommensurate
rates, so that the field seen in the body sweeps the whole sphere — what an ellipsoid fit
needs (with one body axis only ever tumbled, the field's component along it would stay
below cos(inclination)). The magnetometer samples it at its own rate with its configured
noise and hard/soft iron.
"""
from __future__ import annotations

import numpy as np

from estimator import quaternion as quat
from estimator.magcal import MagCalibration
from estimator.measurements import MagSample

from .sensors import MagConfig, MagSensor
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
