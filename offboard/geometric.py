"""Geometric / differential-flatness baseline controller (body rates + collective thrust).

Position PID with the trajectory's acceleration as feed-forward gives a desired thrust
vector; its direction and the reference yaw give the desired attitude; the attitude error
(body frame) through a proportional gain plus the reference body rates gives the rate
command. This is the baseline the MPC has to beat, so it is a fair one: it compensates
rotor drag and carries an integrator for the thrust-model error.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator import NavState
from estimator import quaternion as quat

from .control import RateCommand
from .model import VehicleParams
from .trajectory import Trajectory


@dataclass(frozen=True)
class GeometricConfig:
    """Gains per world axis (x, y, z) and per body axis for attitude."""

    kp: tuple[float, float, float] = field(default=(14.0, 14.0, 18.0), metadata={"range": (0.0, 1000.0), "unit": "1/s^2"})
    kv: tuple[float, float, float] = field(default=(7.0, 7.0, 8.0), metadata={"range": (0.0, 200.0), "unit": "1/s"})
    ki: tuple[float, float, float] = field(default=(3.0, 3.0, 4.0), metadata={"range": (0.0, 200.0), "unit": "1/s^3"})
    # Bounds the integrator's share of the commanded acceleration.
    integral_limit: float = field(default=2.0, metadata={"range": (0.0, 20.0), "unit": "m/s^2"})
    k_att: tuple[float, float, float] = field(default=(16.0, 16.0, 8.0), metadata={"range": (0.0, 200.0), "unit": "1/s"})
    drag_compensation: bool = True


def _shortest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion of the smallest rotation taking unit vector ``a`` onto unit vector ``b``, (3,)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    angle = np.arctan2(s, float(a @ b))
    if s < 1e-9:
        # Parallel: nothing to do; antiparallel: any perpendicular axis serves.
        if angle < 1.0:
            return quat.IDENTITY.copy()
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return quat.exp(np.pi * perp / np.linalg.norm(perp))
    return quat.exp(axis / s * angle)


class GeometricController:
    """Implements ``offboard.control.Controller``."""

    name = "geometric"

    def __init__(self, params: VehicleParams, config: GeometricConfig = GeometricConfig()):
        self.params = params
        self.config = config
        self._kp = np.asarray(config.kp)
        self._kv = np.asarray(config.kv)
        self._ki = np.asarray(config.ki)
        self._k_att = np.asarray(config.k_att)
        self._drag = np.asarray(params.rotor_drag)
        self._rate_max = np.asarray(params.body_rate_max)
        self._g = np.array([0.0, 0.0, params.gravity])
        self.reset()

    def reset(self) -> None:
        self._integral = np.zeros(3)
        self._last_t: float | None = None

    def update(self, t: float, state: NavState, trajectory: Trajectory) -> RateCommand:
        ref = trajectory.sample(t)
        p_ref, v_ref, a_ref = ref.p[0], ref.v[0], ref.a[0]
        e_p = state.p - p_ref
        e_v = state.v - v_ref
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        self._integral += self._ki * e_p * dt
        lim = self.config.integral_limit
        self._integral = np.clip(self._integral, -lim, lim)

        R = quat.to_matrix(state.q)
        a_des = a_ref - self._kp * e_p - self._kv * e_v - self._integral + self._g
        if self.config.drag_compensation:
            a_des = a_des + R @ (self._drag * (R.T @ state.v))

        m = self.params.mass
        c_min, c_max = self.params.thrust_min / m, self.params.thrust_max / m
        z_b = R[:, 2]
        thrust = float(np.clip(a_des @ z_b, c_min, c_max))

        norm = np.linalg.norm(a_des)
        q_ref = ref.q[0]
        z_ref = quat.rotate(q_ref, np.array([0.0, 0.0, 1.0]))
        z_d = a_des / norm if norm > 1e-6 else z_ref
        # Tilt the reference attitude by the smallest rotation taking its thrust axis onto the
        # desired one: heading stays the reference's own, in whatever chart it was built,
        # and nothing degenerates when the reference flies inverted (the race's Split-S).
        q_d = quat.multiply(_shortest_rotation(z_ref, z_d), q_ref)
        q_e = quat.multiply(quat.conjugate(state.q), q_d)
        e_att = 2.0 * np.sign(q_e[0] if q_e[0] != 0 else 1.0) * q_e[1:]
        # Reference rates live in the reference body frame; express them in ours.
        omega_ff = quat.rotate(q_e, ref.omega[0])
        rates = np.clip(omega_ff + self._k_att * e_att, -self._rate_max, self._rate_max)
        return RateCommand(t=t, body_rates=rates, thrust=thrust, angular_accel=ref.omega_dot[0])
