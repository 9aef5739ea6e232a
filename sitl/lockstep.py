"""Lockstep experiments: world, FC, sensors, estimator and controller in one process on
simulated time. Deterministic for a seed; nothing sleeps.

The vehicle is handed over hovering at the trajectory's first point: during a pre-roll
the controller flies on the true state while the estimator aligns and converges, then the
trajectory starts (trajectory time 0) and, with ``state_source="ekf"``, the controller
switches to the estimate. Like an operator (and the service's "ready" state), the start
waits after the minimum pre-roll until the estimator's heading is known to
``ready_heading_sigma_deg``: in hover only the magnetometer (≈ 6° per sample at 63°
inclination) tells the heading, a lap started on a 3° heading error pays for it in the
first metres, and with the gyro-bias uncertainty the filter needs ~10 s of hover to
reach 2° (a vehicle's estimator has been running far longer when it takes off). Metrics cover the trajectory itself, ``[0, duration]``.

A measurement's ``t`` is re-stamped as a link would: arrival time minus the latency the
estimator is configured with. With the configured latency equal to the sensor's, that is
the true time of validity; with it set to zero the delay is left uncompensated.

Faults and failsafes (``sitl.faults``): an optional ``FaultInjector`` decides, from the
trajectory start on, which measurements reach the companion and how they look, whether the
FC link is up (setpoints and FC commands cross only then) and which solves fail. An
optional ``supervisor`` — the service's in-flight failsafe rules — sees each tick what the
service would (``CompanionView``); when it returns an action the run stops commanding for
good: ``hold`` / ``land`` are requested from the FC (over the link, re-sent like
``links.FcLink`` does until one gets through or the attempts are used up), ``fc`` leaves
the vehicle to the FC's own logic (its offboard-loss failsafe). The run then goes on to
the trajectory's end (or touchdown) so that what the FC does is in the log. The companion
sees the FC's armed state and mode while the link is up, frozen while it is down, and
counts the FC as connected until ``heartbeat_timeout_s`` after the link went down.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from estimator import AttitudeSample, GnssFix, ImuSample, MagSample, NavState
from estimator import quaternion as quat
from links import FcLinkConfig
from offboard import PositionTable, Trajectory
from offboard.pilot import Pilot
from offboard.stats import trajectory_statistics

from .fc import FcMode
from .faults import FaultInjector
from .metrics import pose_errors
from .vehicle import SimConfig, SimVehicle

# The service's FC link: heartbeat timeout and command retries, as the lockstep link models them.
_FC_LINK = FcLinkConfig()


@dataclass
class FlightLog:
    """Per control tick: ``t`` (N,) process time, ``tau`` (N,) trajectory time, truth
    ``p``/``v`` (N, 3) and ``q`` (N, 4), estimate ``est_p``/``est_q`` (or None), commands
    ``rates`` (N, 3) and ``thrust`` (N,) mass-normalised, controller ``solve_ms`` (N,), and
    ``est_nees`` (N,) the normalised estimation error squared of position, attitude and
    velocity (9 dof: a consistent filter averages 9). ``fc_mode`` (N,) the FC's ``FcMode``
    value, -1 when disarmed; ``commanded`` (N,) True where a setpoint reached the FC.
    ``events``: failsafe events ``{t (trajectory time), source ("companion" | "fc"),
    action, reason}``; ``control_end_tau``: trajectory time at which the companion lost
    control of the vehicle (its own failsafe or the FC leaving offboard), None if never;
    ``fc_final_mode``: "offboard", "hold", "land" or "disarmed" at the end of the run."""

    t: np.ndarray
    tau: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    rates: np.ndarray
    thrust: np.ndarray
    solve_ms: np.ndarray
    est_p: np.ndarray | None
    est_v: np.ndarray | None
    est_q: np.ndarray | None
    est_nees: np.ndarray | None
    crashed: bool
    completed: bool
    wall_s: float
    measurements: dict[str, list] = field(default_factory=dict)
    estimator_health: dict = field(default_factory=dict)
    pilot_counters: dict = field(default_factory=dict)
    fc_mode: np.ndarray | None = None
    commanded: np.ndarray | None = None
    events: list[dict] = field(default_factory=list)
    control_end_tau: float | None = None
    fc_final_mode: str = "offboard"


@dataclass(frozen=True, slots=True)
class CompanionView:
    """What the service would know at tick ``t`` (process time): the fields of
    ``companion.flight.Observation`` it needs in flight, and the reference position (3,)
    ENU the vehicle should be at."""

    t: float
    fc_connected: bool
    fc_armed: bool
    fc_offboard: bool
    last_imu_t: float | None
    last_gnss_t: float | None
    gnss_fix: int | None
    state: NavState | None
    consecutive_fallbacks: int
    reference_position: np.ndarray


Supervisor = Callable[[CompanionView], "tuple[str, str] | None"]
"""The in-flight failsafe rules: ``(action, reason)`` with action "hold", "land" or "fc", or None."""


@dataclass(frozen=True)
class LockstepConfig:
    control_rate_hz: float = field(default=100.0, metadata={"range": (10.0, 1000.0), "unit": "Hz"})
    preroll_s: float = field(default=2.0, metadata={"range": (0.0, 60.0), "unit": "s"})
    # The start waits for this heading 1-σ (with an estimator), at most max_preroll_s.
    ready_heading_sigma_deg: float = field(default=2.0, metadata={"range": (0.01, 180.0), "unit": "deg"})
    max_preroll_s: float = field(default=20.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    tail_s: float = field(default=0.5, metadata={"range": (0.0, 60.0), "unit": "s"})
    # Keep raw measurements in the log (for plots and replay); costs memory on long runs.
    keep_measurements: bool = True


def _truth_nav(vehicle: SimVehicle) -> NavState:
    s = vehicle.truth()
    return NavState(t=s.t, p=s.p.copy(), v=s.v.copy(), q=s.q.copy(), omega=s.omega.copy())


def _nees(est: NavState, truth: NavState) -> float:
    """``e^T P^-1 e`` over [δp, δθ, δv] in the filter's convention (δθ world frame:
    q_true = Exp(δθ) ⊗ q_est)."""
    dtheta = quat.log(quat.multiply(truth.q, quat.conjugate(est.q)))
    e = np.concatenate([truth.p - est.p, dtheta, truth.v - est.v])
    return float(e @ np.linalg.solve(est.covariance[:9, :9], e))


class _FcRequests:
    """FC mode requests ("hold", "land") over the lockstep link, re-sent as ``links.FcLink``
    re-sends commands: an attempt when asked, another every ``command_retry_s`` while
    none has crossed, ``command_attempts`` in all; an attempt crosses only while the link
    is up."""

    def __init__(self, vehicle: SimVehicle, link: FcLinkConfig) -> None:
        self._vehicle, self._link = vehicle, link
        self._pending: list[list] = []  # [name, next attempt time, attempts left]

    def send(self, name: str, t: float) -> None:
        self._pending.append([name, t, self._link.command_attempts])

    def service(self, t: float, link_up: bool) -> list[tuple[str, bool]]:
        """Attempts due at ``t``; (name, delivered) of each request that finished."""
        done = []
        for req in list(self._pending):
            name, due, left = req
            if t < due - 1e-9:
                continue
            if link_up or left <= 1:
                if link_up:
                    getattr(self._vehicle.fc, f"request_{name}")()
                done.append((name, link_up))
                self._pending.remove(req)
            else:
                req[1], req[2] = due + self._link.command_retry_s, left - 1
        return done


def _check_faults(faults: FaultInjector, trajectory: Trajectory, pilot: Pilot) -> None:
    late = [f for f in faults.faults if f.t >= trajectory.duration]
    if late:
        raise ValueError(f"fault {late[0].kind}@{late[0].t:g} starts after the trajectory ends "
                         f"({trajectory.duration:.2f} s)")
    if any(f.kind == "solver_failure" for f in faults.faults) and not hasattr(pilot.controller, "fail_next"):
        raise ValueError(f"solver_failure needs a controller that can fail its solve (mpc), not "
                         f"{getattr(pilot.controller, 'name', type(pilot.controller).__name__)}")


def _fc_mode_name(vehicle: SimVehicle) -> str:
    return vehicle.fc.mode.name.lower() if vehicle.fc.armed else "disarmed"


def fly(
    trajectory: Trajectory,
    sim: SimConfig,
    pilot: Pilot,
    *,
    estimator_latency: dict[type, float] | None = None,
    state_source: str = "truth",
    seed: int = 0,
    config: LockstepConfig = LockstepConfig(),
    faults: FaultInjector | None = None,
    supervisor: Supervisor | None = None,
) -> FlightLog:
    """Fly ``trajectory`` in lockstep with ``pilot`` and return the log.

    The pilot's estimator (if it has one) is fed every measurement that reaches the
    companion; it is required for ``state_source="ekf"``. ``estimator_latency``: latency
    per measurement type that the estimator is told (re-stamping, see the module
    docstring). ``faults`` / ``supervisor``: see the module docstring; the supervisor
    runs from the trajectory's start, on the state the controller flies on. A fault
    starting after the trajectory's end, or ``solver_failure`` with a controller that
    cannot fail on request, is a ValueError.
    """
    estimator = pilot.estimator
    if state_source not in ("truth", "ekf"):
        raise ValueError(f"state_source must be 'truth' or 'ekf', not {state_source!r}")
    if state_source == "ekf" and estimator is None:
        raise ValueError("state_source='ekf' needs an estimator")
    if faults is not None:
        _check_faults(faults, trajectory, pilot)
    latency = estimator_latency or {}
    wall0 = time.perf_counter()
    start = trajectory.sample(0.0)
    vehicle = SimVehicle(sim, seed=seed, position=tuple(start.p[0]), yaw=float(start.yaw[0]), hovering=True)
    fc = vehicle.fc
    pilot.reset()

    tick = 1.0 / config.control_rate_hz
    n = int(np.ceil((max(config.preroll_s, config.max_preroll_s) + trajectory.duration + config.tail_s) / tick)) + 1
    t_log = np.zeros(n)
    p_log, v_log, rates_log = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    q_log = np.zeros((n, 4))
    thrust_log, solve_log = np.zeros(n), np.zeros(n)
    nees = np.full(n, np.nan)
    est_p = np.full((n, 3), np.nan) if estimator is not None else None
    est_v = np.full((n, 3), np.nan) if estimator is not None else None
    est_q = np.full((n, 4), np.nan) if estimator is not None else None
    fc_mode_log = np.zeros(n, dtype=int)
    commanded = np.zeros(n, dtype=bool)
    kept: dict[str, list] = {"imu": [], "gnss": [], "mag": [], "attitude": []}
    kinds = {ImuSample: "imu", GnssFix: "gnss", MagSample: "mag", AttitudeSample: "attitude"}
    ready_sigma = np.radians(config.ready_heading_sigma_deg)
    requests = _FcRequests(vehicle, _FC_LINK)
    events: list[dict] = []
    # The companion's side: last arrivals, the FC as last seen over the link, fallbacks.
    last_imu: float | None = None
    last_gnss: float | None = None
    last_fix: int | None = None
    link_up_t, seen_armed, seen_mode = 0.0, fc.armed, fc.mode
    fallbacks = 0
    stopped = False  # the supervisor has failed safe: no setpoint is sent again
    reference = PositionTable(trajectory) if supervisor is not None else None
    control_end: float | None = None
    fc_before = (fc.armed, fc.failsafe)
    t_start: float | None = None
    crashed = False
    k = 0
    for k in range(n):
        t = k * tick
        link_up = faults is None or faults.fc_link_up(t)
        for arrival, m in vehicle.advance(t):
            stamp = arrival - latency.get(type(m), 0.0)
            if faults is not None:
                got = faults.deliver(arrival, m, stamp)
                if got is None:
                    continue
                stamp, m = got
            if isinstance(m, ImuSample):
                last_imu = arrival
            elif isinstance(m, GnssFix):
                last_gnss, last_fix = arrival, int(m.fix_quality)
            if estimator is not None:
                pilot.add(dataclasses.replace(m, t=stamp))
            if config.keep_measurements and not isinstance(m, ImuSample):
                kept[kinds[type(m)]].append(m)
        if link_up:
            link_up_t, seen_armed, seen_mode = t, fc.armed, fc.mode
        truth = _truth_nav(vehicle)
        est = None
        if estimator is not None:
            est = pilot.estimate(t)
            if est is not None:
                est_p[k], est_v[k], est_q[k] = est.p, est.v, est.q
                nees[k] = _nees(est, truth)
        if t_start is None and t >= config.preroll_s - 1e-9:
            ready = estimator is None or (est is not None and est.heading_sigma <= ready_sigma)
            if ready or t >= config.max_preroll_s - 1e-9:
                t_start = t
                if faults is not None:
                    faults.start(t_start)
        tau = t - t_start if t_start is not None else -config.preroll_s

        def event(source: str, action: str, reason: str) -> None:
            events.append({"t": float(tau), "source": source, "action": action, "reason": reason})

        if fc.failsafe and not fc_before[1]:
            event("fc", _fc_mode_name(vehicle), "offboard setpoints lost")
        if fc_before[0] and not fc.armed:
            event("fc", "disarmed", "touchdown")
        fc_before = (fc.armed, fc.failsafe)
        if control_end is None and t_start is not None and not (fc.armed and fc.mode == FcMode.OFFBOARD):
            control_end = t
        use_est = state_source == "ekf" and t_start is not None
        state = est if use_est else truth
        if supervisor is not None and t_start is not None and not stopped:
            decision = supervisor(CompanionView(
                t=t, fc_connected=t - link_up_t <= _FC_LINK.heartbeat_timeout_s, fc_armed=seen_armed,
                fc_offboard=seen_mode == FcMode.OFFBOARD, last_imu_t=last_imu, last_gnss_t=last_gnss,
                gnss_fix=last_fix, state=state, consecutive_fallbacks=fallbacks,
                reference_position=reference(tau)))
            if decision is not None:
                action, reason = decision
                stopped = True
                control_end = t if control_end is None else control_end
                event("companion", action, reason)
                if action in ("hold", "land"):
                    requests.send(action, t)
        for name, delivered in requests.service(t, link_up):
            event("fc", name if delivered else _fc_mode_name(vehicle),
                  "companion request" if delivered else f"companion {name} request lost on the link")
        if stopped:
            rates_log[k], thrust_log[k], solve_log[k] = np.nan, np.nan, np.nan
        else:
            if use_est and est is None:
                raise RuntimeError("estimator not aligned within the pre-roll (max_preroll_s)")
            if faults is not None and faults.solver_fails(t):
                pilot.controller.fail_next(1)
            cmd = pilot.command(t, tau, state, trajectory)
            fallbacks = fallbacks + 1 if cmd.source == "fallback" else 0
            solve_log[k] = cmd.solve_ms
            if faults is None or not faults.setpoint_lost(t):
                vehicle.set_setpoint(cmd.body_rates, cmd.thrust_normalized, cmd.angular_accel)
                commanded[k] = True
            rates_log[k], thrust_log[k] = cmd.body_rates, cmd.thrust
        t_log[k] = t
        p_log[k], v_log[k], q_log[k] = truth.p, truth.v, truth.q
        fc_mode_log[k] = int(fc.mode) if fc.armed else -1
        if vehicle.crashed:
            crashed = True
            break
        if t_start is not None and tau >= trajectory.duration + config.tail_s - 1e-9:
            break
        if control_end is not None and not fc.armed:
            break  # landed: nothing more happens
    sl = slice(0, k + 1)
    t_start = t_log[k] + 1.0 if t_start is None else t_start
    reached_end = t_log[k] - t_start >= trajectory.duration + config.tail_s - 1e-6
    return FlightLog(
        t=t_log[sl], tau=t_log[sl] - t_start, p=p_log[sl], v=v_log[sl], q=q_log[sl],
        rates=rates_log[sl], thrust=thrust_log[sl], solve_ms=solve_log[sl],
        est_p=None if est_p is None else est_p[sl], est_v=None if est_v is None else est_v[sl],
        est_q=None if est_q is None else est_q[sl], est_nees=nees[sl],
        crashed=crashed, completed=not crashed and control_end is None and reached_end,
        wall_s=time.perf_counter() - wall0, measurements=kept if config.keep_measurements else {},
        estimator_health=estimator.health() if estimator is not None else {},
        pilot_counters=dict(pilot.counters), fc_mode=fc_mode_log[sl], commanded=commanded[sl], events=events,
        control_end_tau=None if control_end is None else control_end - t_start, fc_final_mode=_fc_mode_name(vehicle),
    )


def flight_metrics(log: FlightLog, trajectory: Trajectory) -> dict:
    """DESIGN.md JSON keys for a flown trajectory: over trajectory time [0, duration], cut
    where the companion lost control (a failsafe; what the FC flies after it is not
    tracking). Solve times are those of the ticks that commanded."""
    end = trajectory.duration + 1e-9 if log.control_end_tau is None else min(trajectory.duration + 1e-9,
                                                                             log.control_end_tau - 1e-9)
    inside = (log.tau >= 0.0) & (log.tau <= end)
    ref = trajectory.sample(log.tau[inside])
    out: dict = {}
    if inside.any():
        out.update(pose_errors(log.p[inside], log.q[inside], ref.p, ref.q, "tracking"))
        if log.est_p is not None:
            ok = inside & np.all(np.isfinite(log.est_p), axis=1)
            out.update(pose_errors(log.est_p[ok], log.est_q[ok], log.p[ok], log.q[ok], "estimation"))
            out["estimation_nees_mean"] = float(np.mean(log.est_nees[ok]))
    solve = log.solve_ms[inside] if inside.any() else log.solve_ms
    solve = solve[np.isfinite(solve)]
    out.update(
        {
            "mpc_solve_ms_median": float(np.median(solve)) if solve.size else None,
            "mpc_solve_ms_p99": float(np.percentile(solve, 99)) if solve.size else None,
            "mpc_solve_ms_max": float(np.max(solve)) if solve.size else None,
            "controller_fallbacks": int(sum(v for k, v in log.pilot_counters.items() if k != "ticks")),
            "completed": bool(log.completed),
            "crashed": bool(log.crashed),
        }
    )
    out.update({f"ref_{k}": v for k, v in trajectory_statistics(trajectory).items()})
    out["wall_s"] = float(log.wall_s)
    # What the closed loop costs: simulated seconds (pre-roll included) per wall second.
    out["sim_s"] = float(log.t[-1])
    out["closed_loop_realtime_factor"] = float(log.t[-1] / log.wall_s) if log.wall_s > 0 else None
    return out
