"""Online estimate of what the MPC's model gets wrong: an external acceleration and a thrust scale.

Why it exists: the MPC plans on ``v̇ = k c R e_z − g e_z − R diag(d) Rᵀ v + a_ext``. With
``k = 1, a_ext = 0`` this is the nominal model, and every error in it — drag the rotor-drag
term misses, a mass or rotor-thrust error (the commanded mass-normalised thrust c then
produces ``k c`` with k ≠ 1), wind, a wrong hover throttle — shows up as a steady tracking
offset, because an MPC without integral action has nothing that removes it. A plain body-rate
MPC with perfect state sits at about 6 cm on the race lap for exactly this reason; estimating
the disturbance and thrust scale online (and feeding angular acceleration forward) is what
took a prototype to 0.6-1.7 cm (issue 4). It also keeps the controller stable at the thrust
limit with a mass error, where the nominal model promises acceleration the vehicle lacks.

How: a 4-state Kalman filter on θ = [a_ext (3, world ENU, m/s²), k] with random-walk process
noise. Between two state estimates the observed mean acceleration ``(v₁ − v₀) / Δt`` minus
the model's known part (gravity, rotor drag at the mean velocity and attitude) must equal
``a_ext + k c z̄`` (c the thrust commanded over the interval, z̄ the mean body z axis), a
measurement linear in θ. Along a lap the thrust direction varies, which separates k from
a_ext; in hover only their vertical sum is observable, which is all the controller needs.
The estimate is clipped to configured bounds so that a bad stretch of state estimates cannot
command the vehicle into the ground.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator import NavState
from estimator import quaternion as quat

from .model import VehicleParams


@dataclass(frozen=True)
class DisturbanceConfig:
    """Noise model and bounds of the disturbance observer."""

    enabled: bool = True
    # 1-σ of one velocity-difference acceleration sample; at 100 Hz a velocity estimate with
    # σ ≈ 2 cm/s gives about 2.8 m/s², a lag-free true state much less.
    accel_noise: float = field(default=3.0, metadata={"range": (1e-3, 100.0), "unit": "m/s^2"})
    # Random-walk intensities: how fast the true disturbance and thrust scale may drift.
    accel_walk: float = field(default=1.0, metadata={"range": (0.0, 100.0), "unit": "m/s^2/sqrt(s)"})
    thrust_scale_walk: float = field(default=0.05, metadata={"range": (0.0, 10.0), "unit": "1/sqrt(s)"})
    # Initial 1-σ of the estimate.
    accel_sigma0: float = field(default=0.5, metadata={"range": (0.0, 100.0), "unit": "m/s^2"})
    thrust_scale_sigma0: float = field(default=0.05, metadata={"range": (0.0, 10.0)})
    accel_max: float = field(default=4.0, metadata={"range": (0.0, 50.0), "unit": "m/s^2"})
    thrust_scale_min: float = field(default=0.7, metadata={"range": (0.1, 1.0)})
    thrust_scale_max: float = field(default=1.3, metadata={"range": (1.0, 10.0)})
    # A longer gap between estimates (a pause, a reset) is not one interval of the model.
    max_interval: float = field(default=0.1, metadata={"range": (1e-3, 10.0), "unit": "s"})


class DisturbanceEstimator:
    """Kalman filter on [a_ext, k]; feed it every state estimate with the thrust that was
    commanded since the previous one."""

    def __init__(self, params: VehicleParams, config: DisturbanceConfig = DisturbanceConfig()):
        self.params = params
        self.config = config
        self._drag = np.asarray(params.rotor_drag, dtype=float)
        self._gravity = np.array([0.0, 0.0, params.gravity])
        self.reset()

    def reset(self) -> None:
        """Back to the nominal model with the initial uncertainty."""
        c = self.config
        self._theta = np.array([0.0, 0.0, 0.0, 1.0])
        self._P = np.diag([c.accel_sigma0**2] * 3 + [c.thrust_scale_sigma0**2])
        # Previous state: time, velocity, body z axis, known acceleration.
        self._last: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def accel(self) -> np.ndarray:
        """External acceleration estimate (3,), world ENU, m/s²."""
        return self._theta[:3].copy()

    @property
    def thrust_scale(self) -> float:
        """Produced / commanded mass-normalised thrust."""
        return float(self._theta[3])

    @property
    def parameter(self) -> np.ndarray:
        """``[a_ext (3), k]`` (4,) as the MPC takes it; nominal when disabled."""
        return self._theta.copy() if self.config.enabled else np.array([0.0, 0.0, 0.0, 1.0])

    def _known(self, state: NavState) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Time, velocity, body z axis (world) and the part of v̇ that does not depend on θ:
        gravity plus rotor drag (3,) world."""
        R = quat.to_matrix(state.q)
        known = -self._gravity - R @ (self._drag * (R.T @ state.v))
        return state.t, np.asarray(state.v, dtype=float), R[:, 2], known

    def update(self, state: NavState, thrust: float | None) -> None:
        """Fold in the interval from the previous state to ``state``.

        ``thrust``: mass-normalised collective thrust (m/s²) commanded over that interval,
        None when nothing was commanded (the interval is then skipped).
        """
        if not self.config.enabled:
            return
        last, self._last = self._last, self._known(state)
        if last is None or thrust is None:
            return
        h = state.t - last[0]
        if not 0.0 < h <= self.config.max_interval:
            return
        c = self.config
        self._P += np.diag([c.accel_walk**2 * h] * 3 + [c.thrust_scale_walk**2 * h])

        z_mean = 0.5 * (last[2] + self._last[2])
        y = (self._last[1] - last[1]) / h - 0.5 * (last[3] + self._last[3])
        H = np.hstack([np.eye(3), thrust * z_mean[:, None]])
        S = H @ self._P @ H.T + np.eye(3) * c.accel_noise**2
        K = np.linalg.solve(S, H @ self._P).T
        self._theta += K @ (y - H @ self._theta)
        # Joseph form keeps P symmetric positive definite over thousands of updates.
        I_KH = np.eye(4) - K @ H
        self._P = I_KH @ self._P @ I_KH.T + K @ K.T * c.accel_noise**2
        self._theta[:3] = np.clip(self._theta[:3], -c.accel_max, c.accel_max)
        self._theta[3] = np.clip(self._theta[3], c.thrust_scale_min, c.thrust_scale_max)
