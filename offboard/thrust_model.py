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
        """Least-squares fit of ``T = a u² + b u`` to logged (setpoint, thrust) pairs.

        In flight the thrust is mass times measured specific force along body z.
        """
        u = np.asarray(u, dtype=float)
        A = np.stack([u * u, u], axis=-1)
        (a, b), *_ = np.linalg.lstsq(A, np.asarray(thrust_n, dtype=float), rcond=None)
        tmax = a + b
        return cls(thrust_max=float(tmax), curve=float(np.clip(a / tmax, 0.0, 0.99)))

    def hover_throttle(self, hover_thrust_n: float) -> float:
        return float(self.normalized(hover_thrust_n))
