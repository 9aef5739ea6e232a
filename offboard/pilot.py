"""The Pilot: estimator + controller + thrust model behind one call per control tick.

Measurements go in (``add``, forwarded to the estimator), a ``PilotCommand`` comes out:
body rates, the FC's normalised thrust and the angular-acceleration feed-forward. The
service and the lockstep experiments drive the same object.

A tick whose controller fails (``RateCommand.ok`` is False, or it raises) or overruns its
budget is flown on the geometric baseline tracking the same reference instead: it costs
well under a millisecond, needs no solver and is stable wherever the reference is
flyable. Every such tick is counted by reason; nothing is retried inside the tick. The
fallback runs only when needed, so the normal tick pays nothing for it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from estimator import NavState

from .control import Controller, RateCommand
from .geometric import GeometricConfig, GeometricController
from .model import VehicleParams
from .thrust_model import ThrustModel
from .trajectory import Trajectory


@dataclass(frozen=True)
class PilotConfig:
    # A solve slower than this misses the 100 Hz tick it was meant for. None: no budget,
    # for lockstep experiments, whose results must not depend on the machine's load.
    solve_budget_ms: float | None = field(default=8.0, metadata={"range": (0.1, 1000.0), "unit": "ms"})
    fallback: GeometricConfig = field(default_factory=GeometricConfig)


@dataclass(frozen=True, slots=True)
class PilotCommand:
    """What goes to the FC: body rates (3,) FLU rad/s, normalised thrust in [0, 1], the
    angular-acceleration feed-forward (3,) rad/s², and who produced it."""

    t: float
    body_rates: np.ndarray
    thrust_normalized: float
    angular_accel: np.ndarray
    thrust: float
    source: str
    solve_ms: float


class Pilot:
    """Owns the estimator (may be None for truth-state experiments), the controller and its
    geometric fallback."""

    def __init__(self, controller: Controller, params: VehicleParams, thrust_model: ThrustModel,
                 estimator=None, config: PilotConfig = PilotConfig()):
        self.controller = controller
        self.estimator = estimator
        self.params = params
        self.thrust_model = thrust_model
        self.config = config
        self._fallback = GeometricController(params, config.fallback)
        self.counters = {"ticks": 0, "solver_failure": 0, "solver_error": 0, "overrun": 0}
        self._on_fallback = False

    def reset(self) -> None:
        self.controller.reset()
        self._fallback.reset()

    def add(self, sample) -> str | None:
        """A measurement for the estimator (``Estimator.add``)."""
        return self.estimator.add(sample)

    def estimate(self, t: float) -> NavState | None:
        return None if self.estimator is None else self.estimator.state_at(t)

    def command(self, t: float, tau: float, state: NavState, trajectory: Trajectory) -> PilotCommand:
        """Command for process time ``t`` at trajectory time ``tau`` from ``state``."""
        self.counters["ticks"] += 1
        w0 = time.perf_counter()
        reason = None
        try:
            cmd = self.controller.update(tau, state, trajectory)
        except (ArithmeticError, RuntimeError, ValueError):
            cmd, reason = None, "solver_error"
        solve_ms = getattr(self.controller, "last_solve_ms", (time.perf_counter() - w0) * 1e3)
        if reason is None and not cmd.ok:
            reason = "solver_failure"
        elif reason is None and self.config.solve_budget_ms is not None and solve_ms > self.config.solve_budget_ms:
            reason = "overrun"
        if reason is None:
            self._on_fallback = False
            return self._to_fc(t, cmd, self.controller.name, solve_ms)
        self.counters[reason] += 1
        if not self._on_fallback:
            # Its integrator last ran at the previous fallback, seconds ago: start it clean.
            self._fallback.reset()
            self._on_fallback = True
        return self._to_fc(t, self._fallback.update(tau, state, trajectory), "fallback", solve_ms)

    def _to_fc(self, t: float, cmd: RateCommand, source: str, solve_ms: float) -> PilotCommand:
        u = float(self.thrust_model.normalized(cmd.thrust * self.params.mass))
        return PilotCommand(t=t, body_rates=cmd.body_rates, thrust_normalized=u, angular_accel=cmd.angular_accel,
                            thrust=cmd.thrust, source=source, solve_ms=solve_ms)
