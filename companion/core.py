"""The companion core: estimator, flight director and pilot behind two calls.

    ingest(measurement, arrival)  every decoded measurement, in arrival order
    tick(t) -> Actions            one control period at process time t

No threads, no clock of its own, no link: what it decides comes back as data (a setpoint
to stream, FC commands to issue, an event) and the caller carries it out. The service
(``companion.service``: threads, queue, links, recorder, telemetry), the lockstep driver
(``companion.lockstep``: the simulated world through a fake FC link) and replay
(``companion.replay``: a recording) drive the same object, so a flight in simulation arms,
takes off and fails safe as the vehicle does, and replay reproduces every decision.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator import GnssFix, ImuSample, MagSample, NavState
from links import FcStatus
from offboard import Pilot, PilotCommand, Trajectory

from .flight import Decision, FailsafeConfig, FlightDirector, MissionConfig, Observation, Phase
from .recording import ESTIMATOR_INPUTS


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Body rates (3,) FLU rad/s and the FC's normalised thrust to stream; ``command`` the
    Pilot's output it came from (None for the idle zero-thrust stream before take-off)."""

    body_rates: np.ndarray
    thrust_normalized: float
    angular_accel: np.ndarray
    command: PilotCommand | None = None


_IDLE = Setpoint(np.zeros(3), 0.0, np.zeros(3))


@dataclass(frozen=True, slots=True)
class Event:
    t: float
    kind: str
    detail: dict


@dataclass(frozen=True, slots=True)
class Actions:
    """What one tick decided: ``phase`` after it; ``estimate`` the estimator's state at
    ``t`` (None before alignment or without an estimator); ``setpoint`` to send (None:
    send nothing); ``commands`` names of FC link methods (``arm``, ``start_offboard``,
    ``hold``, ``land``, ``disarm``) in order; ``event`` when the phase changed or a
    failsafe fired."""

    t: float
    phase: Phase
    estimate: NavState | None
    setpoint: Setpoint | None
    commands: tuple[str, ...] = ()
    event: Event | None = None


class CompanionCore:
    """One flight of ``trajectory`` (module docstring). ``pilot.estimator`` may be None
    (experiments on the true state): then the state handed to ``tick`` decides too.
    ``heartbeat_timeout_s``: the FC counts as connected until this long after its last
    heartbeat was ingested (the FC link's own rule, derived here from the ingested stream
    so that replay decides the same)."""

    def __init__(self, pilot: Pilot, trajectory: Trajectory, mission: MissionConfig, failsafe: FailsafeConfig,
                 heartbeat_timeout_s: float) -> None:
        self.pilot = pilot
        self.estimator = pilot.estimator
        self.trajectory = trajectory
        self.director = FlightDirector(trajectory, mission, failsafe)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.counters = {"ingested": 0, "estimator_rejected": 0, "ticks": 0, "fallback_ticks": 0}
        self.fc_status: FcStatus | None = None
        self._fc_status_arrival = -math.inf
        self._last_imu_arrival: float | None = None
        self._last_gnss_arrival: float | None = None
        self._last_fix: int | None = None
        self._mag_seen = False
        self._consecutive_fallbacks = 0

    def ingest(self, m, arrival: float) -> str | None:
        """One measurement (``t`` its time of validity on the process clock) that arrived at
        ``arrival``; the estimator's verdict (``Estimator.add``) or None."""
        self.counters["ingested"] += 1
        if isinstance(m, FcStatus):
            self.fc_status, self._fc_status_arrival = m, arrival
            return None
        if not isinstance(m, ESTIMATOR_INPUTS):
            return None
        verdict = self.estimator.add(m) if self.estimator is not None else None
        if verdict == "rejected":
            self.counters["estimator_rejected"] += 1
        if isinstance(m, ImuSample):
            self._last_imu_arrival = arrival
        elif isinstance(m, GnssFix):
            self._last_gnss_arrival, self._last_fix = arrival, int(m.fix_quality)
        elif isinstance(m, MagSample):
            self._mag_seen = True
        return verdict

    def refuse(self, t: float, reason: str) -> None:
        """Never fly in this run (a condition the caller found at start-up)."""
        self.director.refuse(t, reason)

    @property
    def phase(self) -> Phase:
        return self.director.phase

    def estimate(self, t: float) -> NavState | None:
        e = self.estimator
        return e.state_at(t) if e is not None and e.aligned else None

    def observe(self, t: float, state: NavState | None) -> Observation:
        st = self.fc_status
        return Observation(
            t=t, fc_connected=st is not None and t - self._fc_status_arrival <= self.heartbeat_timeout_s,
            fc_armed=None if st is None else st.armed, fc_offboard=st is not None and st.mode == "OFFBOARD",
            last_imu_t=self._last_imu_arrival, last_gnss_t=self._last_gnss_arrival, gnss_fix=self._last_fix,
            mag_seen=self._mag_seen, state=state, consecutive_fallbacks=self._consecutive_fallbacks,
        )

    def tick(self, t: float, flown_state: NavState | None = None) -> Actions:
        """One control period at process time ``t``. The controller flies on the estimate,
        or on ``flown_state`` when given (a truth-state experiment); the flight director
        decides on the estimate whenever there is an estimator, as on the vehicle."""
        self.counters["ticks"] += 1
        est = self.estimate(t)
        decision: Decision = self.director.step(self.observe(t, est if self.estimator is not None else flown_state))
        setpoint = None
        state = flown_state if flown_state is not None else est
        if decision.phase == Phase.READY and decision.event is not None and state is not None:
            self._prepare(t, state)
        if decision.track is not None and state is not None:
            flight, tau = decision.track
            cmd = self.pilot.command(t, tau, state, flight)
            fallback = cmd.source == "fallback"
            self._consecutive_fallbacks = self._consecutive_fallbacks + 1 if fallback else 0
            self.counters["fallback_ticks"] += fallback
            setpoint = Setpoint(cmd.body_rates, cmd.thrust_normalized, cmd.angular_accel, cmd)
        elif decision.idle:
            setpoint = _IDLE
        event = Event(t, *decision.event) if decision.event is not None else None
        return Actions(t, decision.phase, est, setpoint, decision.commands, event)

    def _prepare(self, t: float, state: NavState) -> None:
        """Once ready on the ground: the controller's reference table of the planned flight
        (~100 ms for a lap) is built now, not in the take-off tick."""
        self.pilot.prepare(self.director.flight)
