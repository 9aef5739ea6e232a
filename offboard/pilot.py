"""The Pilot: estimator + controller + thrust model behind one call per control tick.

Measurements go in (``add``, forwarded to the estimator), a ``PilotCommand`` comes out:
body rates, the FC's normalised thrust and the angular-acceleration feed-forward. The
service and the lockstep experiments drive the same object.

For a ``WindowController`` (the MPC) the Pilot owns what sits around the solver: the
reference sampler on the controller's grid (built once per trajectory; ``prepare`` builds it
before the first tick), the disturbance / thrust-scale observer — fed the thrust that was
actually flown, the fallback's included, since that is what moved the vehicle — and the one
fallback.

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

from .control import Controller, RateCommand, WindowController
from .disturbance import DisturbanceConfig, DisturbanceEstimator
from .geometric import GeometricConfig, GeometricController
from .model import VehicleParams
from .sampler import ReferenceSampler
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
    """Owns the estimator (may be None for truth-state experiments), the controller, its
    geometric fallback and, for a ``WindowController``, the reference sampler and the
    disturbance observer (``disturbance``; its settings are the controller's
    ``config.disturbance`` when it has one)."""

    def __init__(self, controller: Controller | WindowController, params: VehicleParams, thrust_model: ThrustModel,
                 estimator=None, config: PilotConfig = PilotConfig()):
        self.controller = controller
        self.estimator = estimator
        self.params = params
        self.thrust_model = thrust_model
        self.config = config
        self._fallback = GeometricController(params, config.fallback)
        self.counters = {"ticks": 0, "solver_failure": 0, "solver_error": 0, "overrun": 0}
        self._on_fallback = False
        self._windowed = hasattr(controller, "command") and hasattr(controller, "reference_grid")
        observer = getattr(getattr(controller, "config", None), "disturbance", DisturbanceConfig())
        self.disturbance = DisturbanceEstimator(params, observer) if self._windowed else None
        self._sampler: ReferenceSampler | None = None
        self._flown_thrust: float | None = None
        self._overrun_next = False

    def reset(self) -> None:
        self.controller.reset()
        self._fallback.reset()
        if self.disturbance is not None:
            self.disturbance.reset()
        self._flown_thrust = None

    def add(self, sample) -> str | None:
        """A measurement for the estimator (``Estimator.add``)."""
        return self.estimator.add(sample)

    def estimate(self, t: float) -> NavState | None:
        return None if self.estimator is None else self.estimator.state_at(t)

    @property
    def prediction(self):
        """The controller's predicted horizon (``offboard.Prediction``: node times, states,
        inputs) for logging and telemetry; None for a controller without one or before its
        first plan."""
        return getattr(self.controller, "prediction", None)

    def prepare(self, trajectory: Trajectory) -> None:
        """Build what flying ``trajectory`` needs (the reference table, ~0.1 s for a lap)
        now, outside any control tick; ``command`` builds it on first use otherwise."""
        if self._windowed and (self._sampler is None or self._sampler.trajectory is not trajectory):
            self._sampler = ReferenceSampler(trajectory, *self.controller.reference_grid, self.params.rotor_drag)

    def overrun_next(self) -> None:
        """Take the next command's solve as over the budget whatever it took: replay uses it
        where the live solve overran, so the fallback flies and the observer and controller
        see what they saw live."""
        self._overrun_next = True

    def command(self, t: float, tau: float, state: NavState, trajectory: Trajectory) -> PilotCommand:
        """Command for process time ``t`` at trajectory time ``tau`` from ``state``."""
        self.counters["ticks"] += 1
        overrun, self._overrun_next = self._overrun_next, False
        w0 = time.perf_counter()
        reason = None
        try:
            cmd = self._controller_command(tau, state, trajectory)
        except (ArithmeticError, RuntimeError, ValueError):
            cmd, reason = None, "solver_error"
        solve_ms = getattr(self.controller, "last_solve_ms", (time.perf_counter() - w0) * 1e3)
        if reason is None and not cmd.ok:
            reason = "solver_failure"
        elif reason is None and (overrun or self.config.solve_budget_ms is not None
                                 and solve_ms > self.config.solve_budget_ms):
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

    def _controller_command(self, tau: float, state: NavState, trajectory: Trajectory) -> RateCommand:
        if not self._windowed:
            return self.controller.update(tau, state, trajectory)
        self.prepare(trajectory)
        if np.all(np.isfinite(state.v)) and np.all(np.isfinite(state.q)):
            self.disturbance.update(state, self._flown_thrust)
        return self.controller.command(state, self._sampler.window(tau), self.disturbance.parameter)

    def _to_fc(self, t: float, cmd: RateCommand, source: str, solve_ms: float) -> PilotCommand:
        u = float(self.thrust_model.normalized(cmd.thrust * self.params.mass))
        # What the FC is asked to produce, saturation included, is what the observer must
        # explain the next state change with.
        self._flown_thrust = float(self.thrust_model.thrust(u)) / self.params.mass
        return PilotCommand(t=t, body_rates=cmd.body_rates, thrust_normalized=u, angular_accel=cmd.angular_accel,
                            thrust=cmd.thrust, source=source, solve_ms=solve_ms)
