"""Collective thrust <-> the flight controller's normalised thrust setpoint.

PX4 takes a normalised collective thrust in [0, 1]; after its THR_MDL_FAC linearisation
the produced thrust is ``T = T_max (k u² + (1 - k) u)`` with ``k`` the residual curve.
The model is identified from flight data by the hover throttle (u at T = m g) and ``k``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ThrustModel:
    """``thrust_max``: collective thrust at u = 1 (N); ``curve``: k in [0, 1)."""

    thrust_max: float = field(default=34.0, metadata={"range": (0.1, 1000.0), "unit": "N"})
    curve: float = field(default=0.0, metadata={"range": (0.0, 0.99)})

    def thrust(self, u: np.ndarray | float) -> np.ndarray | float:
        """Collective thrust (N) produced by normalised setpoint ``u``."""
        u = np.clip(u, 0.0, 1.0)
        return self.thrust_max * (self.curve * u * u + (1.0 - self.curve) * u)

    def normalized(self, thrust_n: np.ndarray | float) -> np.ndarray | float:
        """Normalised setpoint in [0, 1] that produces ``thrust_n`` (N), saturating."""
        y = np.clip(np.asarray(thrust_n, dtype=float) / self.thrust_max, 0.0, 1.0)
        k = self.curve
        if k < 1e-9:
            return y if np.ndim(y) else float(y)
        # Positive root of k u² + (1 - k) u - y = 0.
        u = np.clip((-(1.0 - k) + np.sqrt((1.0 - k) ** 2 + 4.0 * k * y)) / (2.0 * k), 0.0, 1.0)
        return u if np.ndim(u) else float(u)

    @classmethod
    def identify(cls, u: np.ndarray, thrust_n: np.ndarray) -> "ThrustModel":
        """Least-squares fit to logged (setpoint, thrust) pairs; see ``identify_thrust``."""
        return identify_thrust(u, thrust_n).model

    def hover_throttle(self, hover_thrust_n: float) -> float:
        return float(self.normalized(hover_thrust_n))


@dataclass(frozen=True)
class ThrustFit:
    """An identified model and how well it explains the data: RMS residual (N), the
    setpoint range the data covered (extrapolating beyond it trusts the quadratic form)
    and the samples fitted."""

    model: ThrustModel
    residual_rms_n: float
    u_min: float
    u_max: float
    samples: int


def motor_lag(x: np.ndarray, dt: float, time_constant: float) -> np.ndarray:
    """First-order lag of ``x`` (n, ...) sampled every ``dt``, exact when ``x[i]`` is held
    over the interval ending at sample i (the FC's zero-order hold); starts at ``x[0]``."""
    alpha = 1.0 - np.exp(-dt / time_constant)
    y = np.empty_like(x)
    y[0] = x[0]
    for i in range(1, len(x)):
        y[i] = y[i - 1] + alpha * (x[i] - y[i - 1])
    return y


def identify_thrust(u: np.ndarray, thrust_n: np.ndarray, dt: float = 0.0,
                    motor_time_constant: float = 0.0) -> ThrustFit:
    """Least-squares fit of ``T = a u² + b u`` (so ``thrust_max = a + b``, ``curve = a / (a + b)``).

    In flight the thrust is the configured mass times the measured specific force along body
    z (a mass error is then absorbed into the model, which is what the controller needs).
    With ``motor_time_constant`` > 0, ``u`` and ``thrust_n`` are time series every ``dt``
    and the motors lag the setpoint: the lag is linear and comes after the motor curve, so
    lagging the regressors u² and u separately is exact and every sample can be used, steps
    included. The first ten time constants only warm the lag up and are not fitted.
    """
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    thrust_n = np.asarray(thrust_n, dtype=float)
    A = np.stack([u * u, u], axis=-1)
    if motor_time_constant > 0.0:
        A = motor_lag(A, dt, motor_time_constant)[int(np.ceil(10.0 * motor_time_constant / dt)):]
        thrust_n = thrust_n[-len(A):]
    (a, b), *_ = np.linalg.lstsq(A, thrust_n, rcond=None)
    tmax = float(a + b)
    model = ThrustModel(thrust_max=tmax, curve=float(np.clip(a / tmax, 0.0, 0.99)))
    predicted = model.thrust_max * (model.curve * A[:, 0] + (1.0 - model.curve) * A[:, 1])
    return ThrustFit(model, float(np.sqrt(np.mean((thrust_n - predicted) ** 2))), float(u.min()), float(u.max()), len(A))
