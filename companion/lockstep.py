"""Lockstep flights: the companion core against the simulated world, on simulated time.

The same ``CompanionCore`` as on the vehicle, driven by ``fly``: the vehicle starts on the
ground below the trajectory's first point, disarmed; the core waits for its sensors, aligns
at rest, streams idle setpoints, arms, enters offboard, climbs to the start, settles and
flies the trajectory, all through ``SimFcLink`` (heartbeats, setpoints, commands re-sent as
``links.FcLink`` does). Its failsafes are the service's, in every flight. Deterministic for a
seed; nothing sleeps. Trajectory time 0 is the director's ``trajectory_t0``; metrics cover
the trajectory, ``[0, duration]``, cut where the companion lost control.

A measurement's ``t`` is re-stamped as a link would: arrival time minus the latency the
estimator is configured with. With the configured latency equal to the sensor's, that is
the true time of validity; with it set to zero the delay is left uncompensated.

Faults (``sitl.faults``): an optional ``FaultInjector`` decides, from trajectory time 0 on,
which measurements reach the companion and how they look, whether the FC link is up
(heartbeats, setpoints and FC commands cross only then) and which solves fail. The run goes
on after a failsafe until touchdown or the trajectory's end, so what the FC does is in the log.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from estimator import AttitudeSample, GnssFix, ImuSample, MagSample, NavState
from estimator import quaternion as quat
from links import FcLinkConfig, FcStatus
from offboard import Pilot, ReferenceSampler, Trajectory
from offboard.stats import trajectory_statistics
from sitl import FaultInjector, FcMode, SimConfig, SimVehicle
from sitl.metrics import attitude_errors, pose_errors

from .core import CompanionCore, Setpoint
from .flight import FailsafeConfig, MissionConfig, Phase


@dataclass(frozen=True)
class LockstepConfig:
    control_rate_hz: float = field(default=100.0, metadata={"range": (10.0, 1000.0), "unit": "Hz"})
    # Longest the core may take from power-up to take-off (sensors, alignment at rest to
    # the mission's heading σ, arming) before the run is abandoned as a RuntimeError.
    max_start_s: float = field(default=60.0, metadata={"range": (1.0, 600.0), "unit": "s"})
    # The mission's ready_timeout_s in lockstep: start after this long aligning whatever the
    # heading σ (noise sweeps whose filter cannot reach it on the ground still fly).
    ready_timeout_s: float = field(default=20.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    tail_s: float = field(default=0.5, metadata={"range": (0.0, 60.0), "unit": "s"})
    # The simulated FC's HEARTBEAT period (its armed state and mode reach the core so often).
    heartbeat_period_s: float = field(default=0.1, metadata={"range": (0.001, 5.0), "unit": "s"})
    # Keep raw measurements in the log (for plots and replay); costs memory on long runs.
    keep_measurements: bool = True


@dataclass
class FlightLog:
    """Per control tick: ``t`` (N,) process time, ``tau`` (N,) trajectory time, truth
    ``p``/``v`` (N, 3) and ``q`` (N, 4), estimate ``est_p``/``est_q`` (or None), commands
    ``rates`` (N, 3) and ``thrust`` (N,) mass-normalised (NaN where nothing was flown),
    controller ``solve_ms`` (N,), and ``est_nees`` (N,) the normalised estimation error
    squared of position, attitude and velocity (9 dof: a consistent filter averages 9).
    ``fc_mode`` (N,) the FC's ``FcMode`` value, -1 when disarmed; ``commanded`` (N,) True
    where a flown setpoint reached the FC; ``phase`` (N,) the core's phase names.
    ``events``: failsafe events ``{t (trajectory time), source ("companion" | "fc"),
    action, reason}``; ``phase_events``: every event of the core ``{t, kind, ...}``
    (process time); ``control_end_tau``: trajectory time at which the companion lost
    control of the vehicle (its own failsafe or the FC leaving offboard), None if never;
    ``fc_final_mode``: "offboard", "hold", "land" or "disarmed" at the end of the run;
    ``rotor_drag``: of the model the controller flew (its reference is drag-aware)."""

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
    phase: np.ndarray | None = None
    events: list[dict] = field(default_factory=list)
    phase_events: list[dict] = field(default_factory=list)
    control_end_tau: float | None = None
    fc_final_mode: str = "offboard"
    rotor_drag: tuple[float, float, float] | None = None


_MODE_NAMES = {FcMode.OFFBOARD: "OFFBOARD", FcMode.HOLD: "AUTO.LOITER", FcMode.LAND: "AUTO.LAND"}
_REQUESTS = {"arm": "arm", "disarm": "disarm", "start_offboard": "request_offboard", "hold": "request_hold",
             "land": "request_land"}


class SimFcLink:
    """The FC link over the simulated FC, as the core sees ``links.FcLink``: HEARTBEATs
    every ``heartbeat_period_s`` while the link is up; setpoints cross only while it is up;
    a command is attempted when asked and, while none has crossed, every ``command_retry_s``,
    ``command_attempts`` in all (an attempt that crosses is answered, accepted or not)."""

    def __init__(self, vehicle: SimVehicle, link: FcLinkConfig, heartbeat_period_s: float) -> None:
        self._vehicle, self._link, self._period = vehicle, link, heartbeat_period_s
        self._next_heartbeat = 0.0
        self._pending: list[list] = []  # [name, next attempt time, attempts left]

    def heartbeat(self, t: float, link_up: bool) -> FcStatus | None:
        if t < self._next_heartbeat - 1e-9:
            return None
        self._next_heartbeat += self._period * max(1, int((t - self._next_heartbeat) / self._period + 1e-9) + 1)
        if not link_up:
            return None
        fc = self._vehicle.fc
        return FcStatus(t, fc.armed, _MODE_NAMES[fc.mode], int(fc.mode), 0)

    def send(self, sp: Setpoint, link_up: bool) -> bool:
        if link_up:
            self._vehicle.set_setpoint(sp.body_rates, sp.thrust_normalized, sp.angular_accel)
        return link_up

    def command(self, name: str, t: float) -> None:
        self._pending.append([name, t, self._link.command_attempts])

    def service(self, t: float, link_up: bool) -> list[tuple[str, bool]]:
        """Attempts due at ``t``; (name, crossed) of each command that finished."""
        done = []
        for req in list(self._pending):
            name, due, left = req
            if t < due - 1e-9:
                continue
            if link_up or left <= 1:
                if link_up:
                    getattr(self._vehicle.fc, _REQUESTS[name])()
                done.append((name, link_up))
                self._pending.remove(req)
            else:
                req[1], req[2] = due + self._link.command_retry_s, left - 1
        return done


_PHASES = tuple(p.value for p in Phase)
_PHASE_INDEX = {p: i for i, p in enumerate(Phase)}
_COLUMNS = {"t": ((), float), "p": ((3,), float), "v": ((3,), float), "q": ((4,), float), "rates": ((3,), float),
            "thrust": ((), float), "solve": ((), float), "est_p": ((3,), float), "est_v": ((3,), float),
            "est_q": ((4,), float), "nees": ((), float), "fc_mode": ((), int), "commanded": ((), bool),
            "phase": ((), int)}


class _Rows:
    """The per-tick log columns (``_COLUMNS``), preallocated for ``n`` ticks, doubled if more."""

    def __init__(self, n: int) -> None:
        self._a = {k: np.zeros((n, *shape), dtype) for k, (shape, dtype) in _COLUMNS.items()}
        self._n = 0

    def add(self, **values) -> None:
        if self._n == len(self._a["t"]):
            self._a = {k: np.concatenate([a, np.zeros_like(a)]) for k, a in self._a.items()}
        for k, v in values.items():
            self._a[k][self._n] = v
        self._n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: a[: self._n] for k, a in self._a.items()}


def _truth_nav(vehicle: SimVehicle) -> NavState:
    s = vehicle.truth()
    # Exactly known: a zero covariance, so the director's σ checks pass on the truth.
    return NavState(t=s.t, p=s.p.copy(), v=s.v.copy(), q=s.q.copy(), omega=s.omega.copy(),
                    covariance=np.zeros((15, 15)))


def _nees(est: NavState, truth: NavState) -> float:
    """``e^T P^-1 e`` over [δp, δθ, δv] in the filter's convention (δθ world frame:
    q_true = Exp(δθ) ⊗ q_est)."""
    dtheta = quat.log(quat.multiply(truth.q, quat.conjugate(est.q)))
    e = np.concatenate([truth.p - est.p, dtheta, truth.v - est.v])
    return float(e @ np.linalg.solve(est.covariance[:9, :9], e))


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
    mission: MissionConfig = MissionConfig(),
    failsafe: FailsafeConfig = FailsafeConfig(),
    fc_link: FcLinkConfig = FcLinkConfig(),
    estimator_latency: dict[type, float] | None = None,
    state_source: str = "truth",
    seed: int = 0,
    config: LockstepConfig = LockstepConfig(),
    faults: FaultInjector | None = None,
    armed_at_start: bool = False,
) -> FlightLog:
    """Fly ``trajectory`` in lockstep through a ``CompanionCore`` around ``pilot`` and
    return the log (module docstring). The mission starts itself (``start="auto"``) and is
    ready at the latest ``config.ready_timeout_s`` after aligning began.

    The pilot's estimator (if it has one) is fed every measurement that reaches the
    companion and decides readiness and failsafes; it is required for
    ``state_source="ekf"``, with ``"truth"`` the controller flies on the true state.
    ``estimator_latency``: latency per measurement type the estimator is told.
    ``armed_at_start``: the FC is armed before the companion starts (it must refuse). A
    fault starting after the trajectory's end, or ``solver_failure`` with a controller
    that cannot fail on request, is a ValueError; a flight that has not taken off after
    ``config.max_start_s`` (and did not refuse) a RuntimeError.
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
    x0, y0 = start.p[0][:2]
    vehicle = SimVehicle(sim, seed=seed, position=(x0, y0, 0.0), yaw=float(start.yaw[0]), hovering=False)
    fc = vehicle.fc
    if armed_at_start:
        fc.arm()
    pilot.reset()
    core = CompanionCore(pilot, trajectory,
                         dataclasses.replace(mission, start="auto", ready_timeout_s=config.ready_timeout_s),
                         failsafe, fc_link.heartbeat_timeout_s)
    link = SimFcLink(vehicle, fc_link, config.heartbeat_period_s)

    tick = 1.0 / config.control_rate_hz
    # Sized for the longest start and a generous take-off; ``np.zeros`` pages are committed
    # only as the rows fill, so a long soak costs what it logs.
    rows = _Rows(int((config.max_start_s + 60.0 + trajectory.duration + config.tail_s) / tick) + 2)
    kept: dict[str, list] = {"imu": [], "gnss": [], "mag": [], "attitude": []}
    kinds = {ImuSample: "imu", GnssFix: "gnss", MagSample: "mag", AttitudeSample: "attitude"}
    events: list[dict] = []       # failsafe events, process time until the end
    phase_events: list[dict] = []
    t_takeoff: float | None = None
    t_start: float | None = None
    control_end: float | None = None
    refused_t: float | None = None
    fc_before = (fc.armed, fc.failsafe)
    crashed = False
    nan3, nan4 = np.full(3, np.nan), np.full(4, np.nan)
    k = 0
    while True:
        t = k * tick
        k += 1
        link_up = faults is None or faults.fc_link_up(t)
        for arrival, m in vehicle.advance(t):
            stamp = arrival - latency.get(type(m), 0.0)
            if faults is not None:
                got = faults.deliver(arrival, m, stamp)
                if got is None:
                    continue
                stamp, m = got
            core.ingest(dataclasses.replace(m, t=stamp), arrival)
            if config.keep_measurements and not isinstance(m, ImuSample):
                kept[kinds[type(m)]].append(m)
        status = link.heartbeat(t, link_up)
        if status is not None:
            core.ingest(status, t)
        truth = _truth_nav(vehicle)

        def event(source: str, action: str, reason: str) -> None:
            events.append({"t": t, "source": source, "action": action, "reason": reason})

        if fc.failsafe and not fc_before[1]:
            event("fc", _fc_mode_name(vehicle), "offboard setpoints lost")
        if fc_before[0] and not fc.armed:
            event("fc", "disarmed", "touchdown")
        fc_before = (fc.armed, fc.failsafe)
        if control_end is None and t_takeoff is not None and not (fc.armed and fc.mode == FcMode.OFFBOARD):
            control_end = t
        if faults is not None and faults.solver_fails(t):
            pilot.controller.fail_next(1)
        a = core.tick(t, truth if state_source == "truth" else None)
        if a.event is not None:
            phase_events.append({"t": t, "kind": a.event.kind, **a.event.detail})
            if a.phase == Phase.TAKEOFF and t_takeoff is None:
                t_takeoff, t_start = t, core.director.trajectory_t0
                if faults is not None:
                    faults.start(t_start)
            if a.event.kind == "failsafe":
                control_end = t if control_end is None else control_end
                refused_t = t if t_takeoff is None else refused_t
                event("companion", a.event.detail["action"], a.event.detail["reason"])
        flown = a.setpoint is not None and a.setpoint.command is not None
        commanded = False
        if a.setpoint is not None:
            lost = faults is not None and flown and faults.setpoint_lost(t)
            commanded = link.send(a.setpoint, link_up and not lost) and flown
        for name in a.commands:
            link.command(name, t)
        for name, crossed in link.service(t, link_up):
            if name in ("hold", "land"):
                event("fc", name if crossed else _fc_mode_name(vehicle),
                      "companion request" if crossed else f"companion {name} request lost on the link")
        cmd = a.setpoint.command if flown else None
        est = a.estimate
        rows.add(t=t, p=truth.p, v=truth.v, q=truth.q, rates=cmd.body_rates if cmd is not None else nan3,
                 thrust=cmd.thrust if cmd is not None else np.nan, solve=cmd.solve_ms if cmd is not None else np.nan,
                 est_p=est.p if est is not None else nan3, est_v=est.v if est is not None else nan3,
                 est_q=est.q if est is not None else nan4, nees=_nees(est, truth) if est is not None else np.nan,
                 fc_mode=int(fc.mode) if fc.armed else -1, commanded=commanded, phase=_PHASE_INDEX[a.phase])
        if vehicle.crashed:
            crashed = True
            break
        if t_start is not None and t - t_start >= trajectory.duration + config.tail_s - 1e-9:
            break
        if control_end is not None and t_takeoff is not None and not fc.armed:
            break  # landed: nothing more happens
        if refused_t is not None and t - refused_t >= 1.0:
            break  # refused to fly; a second of ticks shows that nothing is sent
        if t_takeoff is None and refused_t is None and t >= config.max_start_s:
            raise RuntimeError(f"the flight did not take off within max_start_s={config.max_start_s:g} s "
                               f"(phase {a.phase.value}: {'estimator not aligned' if a.estimate is None else 'not ready'})")
    r = rows.arrays()
    t_log = r["t"]
    t0 = t_log[-1] + 1.0 if t_start is None else t_start
    reached_end = t_log[-1] - t0 >= trajectory.duration + config.tail_s - 1e-6
    has_est = estimator is not None
    return FlightLog(
        t=t_log, tau=t_log - t0, p=r["p"], v=r["v"], q=r["q"], rates=r["rates"], thrust=r["thrust"],
        solve_ms=r["solve"], est_p=r["est_p"] if has_est else None, est_v=r["est_v"] if has_est else None,
        est_q=r["est_q"] if has_est else None, est_nees=r["nees"],
        crashed=crashed, completed=not crashed and control_end is None and reached_end,
        wall_s=time.perf_counter() - wall0, measurements=kept if config.keep_measurements else {},
        estimator_health=estimator.health() if has_est else {},
        pilot_counters=dict(pilot.counters), fc_mode=r["fc_mode"], commanded=r["commanded"],
        phase=np.array(_PHASES, dtype=object)[r["phase"]], events=[{**e, "t": float(e["t"] - t0)} for e in events],
        phase_events=phase_events, control_end_tau=None if control_end is None else control_end - t0,
        fc_final_mode=_fc_mode_name(vehicle), rotor_drag=tuple(pilot.params.rotor_drag),
    )


def flight_metrics(log: FlightLog, trajectory: Trajectory) -> dict:
    """DESIGN.md JSON keys for a flown trajectory: over trajectory time [0, duration], cut
    where the companion lost control (a failsafe; what the FC flies after it is not
    tracking). ``tracking_*_attitude*`` against the attitude the controller was asked to
    fly (the drag-aware reference of ``log.rotor_drag``), ``tracking_dragfree_*_rmse_deg``
    against the trajectory's own. Solve times are those of the ticks that commanded."""
    end = trajectory.duration + 1e-9 if log.control_end_tau is None else min(trajectory.duration + 1e-9,
                                                                             log.control_end_tau - 1e-9)
    inside = (log.tau >= 0.0) & (log.tau <= end)
    out: dict = {}
    if inside.any():
        tau = log.tau[inside]
        ref = trajectory.sample(tau)
        out.update(pose_errors(log.p[inside], log.q[inside], ref.p, ref.q, "tracking"))
        out.update(attitude_errors(log.q[inside], ref.q, "tracking_dragfree"))
        if log.rotor_drag is not None:
            sampler = ReferenceSampler(trajectory, 1, 0.01, log.rotor_drag)
            asked = np.array([sampler.window(x).q[0] for x in tau])
            out.update(attitude_errors(log.q[inside], asked, "tracking"))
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
    # What the closed loop costs: simulated seconds (ground, alignment and take-off
    # included) per wall second.
    out["sim_s"] = float(log.t[-1])
    out["closed_loop_realtime_factor"] = float(log.t[-1] / log.wall_s) if log.wall_s > 0 else None
    return out
