"""What every controller consumes and produces.

A controller maps (time, estimated state, trajectory) to a body-rate command
(``Controller``), or — agilicious' ``getCommand(state, setpoints)`` — the state and a
reference window sampled for it, with the model-error estimate, to one
(``WindowController``: the Pilot owns the sampler, the disturbance observer and the
fallback). The Pilot and the experiment runners only see these protocols, so controllers are
interchangeable.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from estimator import NavState

from .trajectory import Reference, Trajectory


@dataclass(frozen=True, slots=True)
class RateCommand:
    """Body rates (3,) FLU rad/s, mass-normalised collective thrust (m/s², along body +z)
    and the reference angular acceleration (3,) rad/s² the rate loop may feed forward."""

    t: float
    body_rates: np.ndarray
    thrust: float
    angular_accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ok: bool = True


class Controller(Protocol):
    """A trajectory-tracking controller at the control rate."""

    name: str

    def reset(self) -> None:
        """Forget internal state (integrators, warm starts)."""

    def update(self, t: float, state: NavState, trajectory: Trajectory) -> RateCommand:
        """Command for time ``t`` given the state estimate valid at ``t``."""


class WindowController(Protocol):
    """A controller that takes the reference as a window on its own grid."""

    name: str

    @property
    def reference_grid(self) -> tuple[int, float]:
        """(intervals, spacing s) of the ``ReferenceSampler`` window ``command`` takes."""

    def reset(self) -> None:
        """Forget internal state (warm starts)."""

    def command(self, state: NavState, reference: Reference, disturbance: np.ndarray) -> RateCommand:
        """Command from the state estimate, the reference window starting at the state's
        time, and the model disturbance ``[a_ext (3) world m/s², thrust scale]``."""
