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
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from estimator import AttitudeSample, GnssFix, ImuSample, MagSample, NavState
from estimator import quaternion as quat
from offboard import Trajectory
from offboard.pilot import Pilot
from offboard.stats import trajectory_statistics

from .metrics import pose_errors
from .vehicle import SimConfig, SimVehicle


@dataclass
class FlightLog:
    """Per control tick: ``t`` (N,) process time, ``tau`` (N,) trajectory time, truth
    ``p``/``v`` (N, 3) and ``q`` (N, 4), estimate ``est_p``/``est_q`` (or None), commands
    ``rates`` (N, 3) and ``thrust`` (N,) mass-normalised, controller ``solve_ms`` (N,), and
    ``est_nees`` (N,) the normalised estimation error squared of position, attitude and
    velocity (9 dof: a consistent filter averages 9)."""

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


def _deliver(sink, arrival: float, m, latency: dict[type, float]) -> None:
    """Hand a measurement to ``sink`` (an Estimator or a Pilot) stamped as a link would."""
    sink.add(dataclasses.replace(m, t=arrival - latency.get(type(m), 0.0)))


def _nees(est: NavState, truth: NavState) -> float:
    """``e^T P^-1 e`` over [δp, δθ, δv] in the filter's convention (δθ world frame:
    q_true = Exp(δθ) ⊗ q_est)."""
    dtheta = quat.log(quat.multiply(truth.q, quat.conjugate(est.q)))
    e = np.concatenate([truth.p - est.p, dtheta, truth.v - est.v])
    return float(e @ np.linalg.solve(est.covariance[:9, :9], e))


def fly(
    trajectory: Trajectory,
    sim: SimConfig,
    pilot: Pilot,
    *,
    estimator_latency: dict[type, float] | None = None,
    state_source: str = "truth",
    seed: int = 0,
    config: LockstepConfig = LockstepConfig(),
) -> FlightLog:
    """Fly ``trajectory`` in lockstep with ``pilot`` and return the log.

    The pilot's estimator (if it has one) is fed every measurement; it is required for
    ``state_source="ekf"``. ``estimator_latency``: latency per measurement type that the
    estimator is told (re-stamping, see the module docstring).
    """
    estimator = pilot.estimator
    if state_source not in ("truth", "ekf"):
        raise ValueError(f"state_source must be 'truth' or 'ekf', not {state_source!r}")
    if state_source == "ekf" and estimator is None:
        raise ValueError("state_source='ekf' needs an estimator")
    latency = estimator_latency or {}
    wall0 = time.perf_counter()
    start = trajectory.sample(0.0)
    vehicle = SimVehicle(sim, seed=seed, position=tuple(start.p[0]), yaw=float(start.yaw[0]), hovering=True)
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
    kept: dict[str, list] = {"imu": [], "gnss": [], "mag": [], "attitude": []}
    kinds = {ImuSample: "imu", GnssFix: "gnss", MagSample: "mag", AttitudeSample: "attitude"}
    ready_sigma = np.radians(config.ready_heading_sigma_deg)
    t_start: float | None = None
    crashed = False
    k = 0
    for k in range(n):
        t = k * tick
        for arrival, m in vehicle.advance(t):
            if estimator is not None:
                _deliver(pilot, arrival, m, latency)
            if config.keep_measurements and not isinstance(m, ImuSample):
                kept[kinds[type(m)]].append(m)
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
        tau = t - t_start if t_start is not None else -config.preroll_s
        use_est = state_source == "ekf" and t_start is not None
        if use_est and est is None:
            raise RuntimeError("estimator not aligned within the pre-roll (max_preroll_s)")
        state = est if use_est else truth
        cmd = pilot.command(t, tau, state, trajectory)
        solve_log[k] = cmd.solve_ms
        vehicle.set_setpoint(cmd.body_rates, cmd.thrust_normalized, cmd.angular_accel)
        t_log[k] = t
        p_log[k], v_log[k], q_log[k] = truth.p, truth.v, truth.q
        rates_log[k], thrust_log[k] = cmd.body_rates, cmd.thrust
        if vehicle.crashed:
            crashed = True
            break
        if t_start is not None and tau >= trajectory.duration + config.tail_s - 1e-9:
            break
    sl = slice(0, k + 1)
    t_start = t_log[k] + 1.0 if t_start is None else t_start
    return FlightLog(
        t=t_log[sl], tau=t_log[sl] - t_start, p=p_log[sl], v=v_log[sl], q=q_log[sl],
        rates=rates_log[sl], thrust=thrust_log[sl], solve_ms=solve_log[sl],
        est_p=None if est_p is None else est_p[sl], est_v=None if est_v is None else est_v[sl],
        est_q=None if est_q is None else est_q[sl], est_nees=nees[sl],
        crashed=crashed, completed=not crashed and t_log[k] - t_start >= trajectory.duration + config.tail_s - 1e-6,
        wall_s=time.perf_counter() - wall0, measurements=kept if config.keep_measurements else {},
        estimator_health=estimator.health() if estimator is not None else {},
        pilot_counters=dict(pilot.counters),
    )


def flight_metrics(log: FlightLog, trajectory: Trajectory) -> dict:
    """DESIGN.md JSON keys for a flown trajectory (over trajectory time [0, duration])."""
    inside = (log.tau >= 0.0) & (log.tau <= trajectory.duration + 1e-9)
    ref = trajectory.sample(log.tau[inside])
    out: dict = {}
    if inside.any():
        out.update(pose_errors(log.p[inside], log.q[inside], ref.p, ref.q, "tracking"))
        if log.est_p is not None:
            ok = inside & np.all(np.isfinite(log.est_p), axis=1)
            out.update(pose_errors(log.est_p[ok], log.est_q[ok], log.p[ok], log.q[ok], "estimation"))
            out["estimation_nees_mean"] = float(np.mean(log.est_nees[ok]))
    solve = log.solve_ms[inside] if inside.any() else log.solve_ms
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
