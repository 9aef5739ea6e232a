"""Faults in flight for lockstep runs (``companion fly --fault KIND@T[:DURATION][=MAGNITUDE]``).

``T`` is trajectory time (tau, s; 0 = the trajectory's start), ``DURATION`` seconds
(omitted: permanent, except where a default is listed), ``MAGNITUDE`` in the kind's unit
(omitted: the ``FaultConfig`` default). A measurement is hit when its time of validity
falls in ``[T, T + DURATION)`` — a device fault happens where the value is produced —
except for ``fc_link_loss``, which hits what crosses the wire in that window.

| kind | what the companion sees | DURATION omitted | MAGNITUDE (default) |
|---|---|---|---|
| ``gps_loss`` | no GNSS fixes | permanent | — |
| ``rtk_float`` | fix quality RTK_FLOAT; reported σ *and* true error of a float solution | permanent | horizontal σ, m (0.2) |
| ``rtk_single`` | fix quality SINGLE, likewise | permanent | horizontal σ, m (1.5) |
| ``gps_glitch`` | positions offset east, σ and quality unchanged (the receiver does not know) | 0.2 s (one epoch at 5 Hz) | offset, m (5) |
| ``mag_interference`` | a constant field added along body +x (a current near the sensor) | permanent | unit field (0.5) |
| ``mag_loss`` | no magnetometer samples | permanent | — |
| ``imu_gap`` | no IMU samples on the companion's stream; the FC's own rate loop flies on | 0.05 s | — |
| ``fc_clock_jump`` | the FC's clock steps by MAGNITUDE (and back at the end); stamps pass the link's ``FcClock`` map | permanent | step, s (+0.5) |
| ``fc_link_loss`` | no FC message reaches the companion, no setpoint or command reaches the FC | permanent | — |
| ``solver_failure`` | the MPC solve fails every control tick (``fail_next``) | permanent | — |

A degraded fix's true error is a first-order Gauss-Markov process per axis with the σ the
receiver reports (vertical ``vertical_sigma_ratio`` times the horizontal) and time constant
``degraded_error_time_constant_s``, started in its stationary distribution: the fix steps
by about σ at the transition and back to the RTK solution at the end, as a receiver's does.

``fc_clock_jump`` goes through the same ``links.FcClock`` the service's FC decoder uses
(``map_fc_clock``): a forward step lowers the offset and resets the map, a backward step
beyond its tolerance is a reboot and resets it too; a backward step inside the tolerance
(``FcClockConfig.backward_tolerance_s``) is followed only once the map's window has passed,
so for ``window_s`` the IMU and attitude stamps are late by the step. ``map_fc_clock =
false`` hands the stepped stamps to the estimator unmapped, to show what the map is for.

``fault_metrics`` scores each fault: RMSE during and after, the largest errors, and its
outcome — what the vehicle did (``hold``, ``land``), or, without a failsafe, ``continue``
(3-D tracking error within ``continue_error_m`` and, with an estimator, its heading error
within ``continue_yaw_deg``) or ``degrade`` (flown on, but outside those bounds). The
heading is the estimate's, not the tracking yaw: the MPC lets yaw lag in fast turns
(race 1 tracks yaw to 6° RMS without any fault).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from estimator import AttitudeSample, FixQuality, GnssFix, ImuSample, LocalFrame, MagSample
from estimator import quaternion as quat
from links import FcClock

from .metrics import pose_errors

FAULT_KINDS = ("gps_loss", "rtk_float", "rtk_single", "gps_glitch", "mag_interference", "mag_loss", "imu_gap",
               "fc_clock_jump", "fc_link_loss", "solver_failure")

# Kind -> (FaultConfig field of its default magnitude, unit); kinds not listed take none.
_MAGNITUDE = {"rtk_float": ("float_sigma_m", "m"), "rtk_single": ("single_sigma_m", "m"),
              "gps_glitch": ("glitch_m", "m"), "mag_interference": ("mag_interference", "field"),
              "fc_clock_jump": ("clock_jump_s", "s")}
# Kind -> FaultConfig field of its default duration; kinds not listed are permanent by default.
_DURATION = {"gps_glitch": "glitch_s", "imu_gap": "imu_gap_s"}
_DEGRADED_QUALITY = {"rtk_float": FixQuality.RTK_FLOAT, "rtk_single": FixQuality.SINGLE}
_SYNTAX = "KIND@T[:DURATION][=MAGNITUDE], e.g. gps_loss@3:1 or gps_glitch@2=10"
# Sample grids and fault edges are both round numbers: a sample at a window's edge must
# not fall on either side by rounding (a 1 s outage at 5 Hz is exactly 5 fixes).
_EDGE = 1e-9


@dataclass(frozen=True)
class FaultConfig:
    """Default magnitudes and durations of the fault kinds, and how outcomes are scored."""

    float_sigma_m: float = field(default=0.2, metadata={"range": (0.01, 10.0), "unit": "m"})
    single_sigma_m: float = field(default=1.5, metadata={"range": (0.1, 100.0), "unit": "m"})
    vertical_sigma_ratio: float = field(default=2.0, metadata={"range": (0.1, 10.0), "unit": ""})
    degraded_error_time_constant_s: float = field(default=30.0, metadata={"range": (0.1, 3600.0), "unit": "s"})
    glitch_m: float = field(default=5.0, metadata={"range": (0.01, 1000.0), "unit": "m"})
    glitch_s: float = field(default=0.2, metadata={"range": (0.001, 3600.0), "unit": "s"})
    mag_interference: float = field(default=0.5, metadata={"range": (0.0, 100.0), "unit": "field"})
    imu_gap_s: float = field(default=0.05, metadata={"range": (0.001, 3600.0), "unit": "s"})
    clock_jump_s: float = field(default=0.5, metadata={"range": (-1000.0, 1000.0), "unit": "s"})
    map_fc_clock: bool = True
    continue_error_m: float = field(default=0.3, metadata={"range": (0.001, 100.0), "unit": "m"})
    continue_yaw_deg: float = field(default=10.0, metadata={"range": (0.01, 180.0), "unit": "deg"})


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` from ``t`` (trajectory time, s) for ``duration`` s (None:
    permanent), ``magnitude`` in the kind's unit (None for kinds without one)."""

    kind: str
    t: float
    duration: float | None = None
    magnitude: float | None = None

    @property
    def end(self) -> float:
        return math.inf if self.duration is None else self.t + self.duration

    def active(self, tau: float) -> bool:
        """``tau`` in ``[t, end)`` (to within rounding)."""
        return self.t - _EDGE <= tau < self.end - _EDGE

    def as_dict(self) -> dict:
        unit = _MAGNITUDE.get(self.kind, (None, None))[1]
        return {"kind": self.kind, "t": self.t, "duration": self.duration, "magnitude": self.magnitude, "unit": unit}


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"fault {spec!r}: {what} {text!r} is not a number; expected {_SYNTAX}") from None
    if not math.isfinite(value):
        raise ValueError(f"fault {spec!r}: {what} must be finite")
    return value


def parse_fault(spec: str, config: FaultConfig = FaultConfig()) -> Fault:
    """``KIND@T[:DURATION][=MAGNITUDE]`` -> Fault with the kind's defaults filled in;
    ValueError naming the problem otherwise."""
    text = spec.strip()
    if "@" not in text:
        raise ValueError(f"fault {spec!r}: expected {_SYNTAX}")
    kind, rest = text.split("@", 1)
    kind = kind.strip()
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault {spec!r}: unknown kind {kind!r}; kinds: {', '.join(FAULT_KINDS)}")
    rest, _, magnitude_text = rest.partition("=")
    t_text, _, duration_text = rest.partition(":")
    t = _number(t_text, "T", spec)
    if t < 0.0:
        raise ValueError(f"fault {spec!r}: T must be >= 0 (trajectory time, 0 = its start)")
    if duration_text:
        duration = _number(duration_text, "DURATION", spec)
        if duration <= 0.0:
            raise ValueError(f"fault {spec!r}: DURATION must be > 0 (omit it for a permanent fault)")
    else:
        duration = getattr(config, _DURATION[kind]) if kind in _DURATION else None
    if kind not in _MAGNITUDE:
        if magnitude_text:
            raise ValueError(f"fault {spec!r}: {kind} takes no magnitude")
        return Fault(kind, t, duration)
    name, unit = _MAGNITUDE[kind]
    if not magnitude_text:
        return Fault(kind, t, duration, getattr(config, name))
    magnitude = _number(magnitude_text, "MAGNITUDE", spec)
    lo, hi = next(f for f in dataclasses.fields(FaultConfig) if f.name == name).metadata["range"]
    if not lo <= magnitude <= hi or (kind == "fc_clock_jump" and magnitude == 0.0):
        zero = ", not 0" if kind == "fc_clock_jump" else ""
        raise ValueError(f"fault {spec!r}: {kind} magnitude {magnitude:g} {unit} out of range [{lo:g}, {hi:g}]{zero}")
    return Fault(kind, t, duration, magnitude)


class FaultInjector:
    """Applies ``faults`` to one lockstep flight.

    ``start(t0)`` sets the process time of trajectory time 0; nothing is active before.
    The lockstep runner asks it, per measurement, what reaches the companion (``deliver``),
    per tick whether the FC link is up (``fc_link_up``: setpoints and commands only pass
    then) and whether the solver is to fail (``solver_fails``). ``affected[i]`` counts
    what fault ``i`` changed or dropped (measurements, setpoints, solves); ``fc_clock_resets``
    the link clock map's resets. ``seed`` drives the degraded-fix errors; ``frame`` turns
    changed positions back into ``lla`` as a receiver would report them.
    """

    def __init__(self, faults: tuple[Fault, ...] | list[Fault], config: FaultConfig = FaultConfig(), seed: int = 0,
                 frame: LocalFrame | None = None) -> None:
        self.faults = tuple(faults)
        self.config = config
        self.frame = frame
        self.affected = [0] * len(self.faults)
        self._t0: float | None = None
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0xFA17]))
        self._error: dict[int, tuple[float, np.ndarray]] = {}  # fault -> (last fix t, error (3,))
        clock_faults = any(f.kind == "fc_clock_jump" for f in self.faults)
        self._clock = FcClock() if clock_faults and config.map_fc_clock else None
        self._clock_faults = clock_faults

    @property
    def fc_clock_resets(self) -> int:
        return 0 if self._clock is None else self._clock.resets

    def start(self, t0: float) -> None:
        self._t0 = t0

    def _active(self, t: float, kind: str):
        """Indices and faults of ``kind`` active at process time ``t``."""
        if self._t0 is None:
            return
        tau = t - self._t0
        for i, f in enumerate(self.faults):
            if f.kind == kind and f.active(tau):
                yield i, f

    def _hit(self, t: float, kind: str) -> list[Fault]:
        """Faults of ``kind`` active at process time ``t``, each counted as having hit."""
        hit = []
        for i, f in self._active(t, kind):
            self.affected[i] += 1
            hit.append(f)
        return hit

    def fc_link_up(self, t: float) -> bool:
        """False while an ``fc_link_loss`` is active at process time ``t`` (not counted)."""
        return next(self._active(t, "fc_link_loss"), None) is None

    def setpoint_lost(self, t: float) -> bool:
        """A setpoint sent at ``t`` is lost (counted on the link-loss fault)."""
        return bool(self._hit(t, "fc_link_loss"))

    def solver_fails(self, t: float) -> bool:
        """The tick at ``t`` must fail its solve (counted)."""
        return bool(self._hit(t, "solver_failure"))

    def deliver(self, arrival: float, m, stamp: float):
        """What the companion gets of measurement ``m`` (sensor time of validity ``m.t``),
        arriving at ``arrival`` and stamped ``stamp`` by the link: ``(stamp, m)``, possibly
        changed, or None when it never arrives."""
        if isinstance(m, (ImuSample, AttitudeSample)):
            if self._hit(arrival, "fc_link_loss"):
                return None
            if isinstance(m, ImuSample) and self._hit(m.t, "imu_gap"):
                return None
            if self._clock_faults:
                stamp = self._fc_stamp(arrival, m, stamp)
            return stamp, m
        if isinstance(m, GnssFix):
            if self._hit(m.t, "gps_loss"):
                return None
            return stamp, self._gnss(m)
        if isinstance(m, MagSample):
            if self._hit(m.t, "mag_loss"):
                return None
            hit = self._hit(m.t, "mag_interference")
            if hit:
                m = dataclasses.replace(m, field=m.field + np.array([sum(f.magnitude for f in hit), 0.0, 0.0]))
            return stamp, m
        return stamp, m

    def _fc_stamp(self, arrival: float, m, stamp: float) -> float:
        """The link's stamp of an FC message whose FC clock may have stepped: the FC stamps
        ``m.t`` plus the active steps; the service maps that with ``FcClock`` (then
        subtracts the configured latency, ``arrival - stamp``)."""
        step = sum(f.magnitude for f in self._hit(m.t, "fc_clock_jump"))
        if self._clock is None:
            return stamp + step
        return self._clock.update(arrival, m.t + step) - (arrival - stamp)

    def _gnss(self, fix: GnssFix) -> GnssFix:
        position, sigma, quality = fix.position, fix.sigma, fix.fix_quality
        for kind in ("rtk_float", "rtk_single"):
            for i, f in self._active(fix.t, kind):
                self.affected[i] += 1
                sigma = f.magnitude * np.array([1.0, 1.0, self.config.vertical_sigma_ratio])
                position = position + self._degraded_error(i, fix.t, sigma)
                quality = _DEGRADED_QUALITY[kind]
        for i, f in self._active(fix.t, "gps_glitch"):
            self.affected[i] += 1
            position = position + np.array([f.magnitude, 0.0, 0.0])
        if position is fix.position and quality == fix.fix_quality:
            return fix
        lla = self.frame.to_geodetic(position) if self.frame is not None and fix.lla is not None else fix.lla
        return dataclasses.replace(fix, position=position, sigma=sigma, fix_quality=quality, lla=lla)

    def _degraded_error(self, i: int, t: float, sigma: np.ndarray) -> np.ndarray:
        """Gauss-Markov error (3,) of degraded fault ``i`` at fix time ``t``."""
        n = self._rng.standard_normal(3)
        last = self._error.get(i)
        if last is None:
            e = sigma * n
        else:
            phi = math.exp(-(t - last[0]) / self.config.degraded_error_time_constant_s)
            e = phi * last[1] + math.sqrt(1.0 - phi * phi) * sigma * n
        self._error[i] = (t, e)
        return e


def _max_norm(e: np.ndarray) -> float | None:
    return float(np.max(np.linalg.norm(e, axis=1))) if len(e) else None


def _yaw_errors_deg(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Yaw (ZYX) of the world-frame error rotation, degrees, as ``sitl.metrics`` defines it."""
    return np.degrees(quat.wrap_angle(quat.to_euler(quat.normalize(quat.multiply(q_a, quat.conjugate(q_b))))[:, 2]))


def _window_stats(log, ref, sel: np.ndarray) -> dict:
    """Tracking/estimation extremes over the ticks ``sel`` (bool (N,)); ``ref`` samples
    the reference at every tick (positions clipped to the trajectory)."""
    out = {
        "tracking_position3d_max_m": _max_norm(log.p[sel] - ref.p[sel]),
        "tracking_yaw_max_deg": float(np.max(np.abs(_yaw_errors_deg(log.q[sel], ref.q[sel])))) if sel.any() else None,
        "estimation_position3d_max_m": None, "estimation_yaw_max_deg": None,
    }
    if log.est_p is not None:
        ok = sel & np.all(np.isfinite(log.est_p), axis=1)
        if ok.any():
            out["estimation_position3d_max_m"] = _max_norm(log.est_p[ok] - log.p[ok])
            out["estimation_yaw_max_deg"] = float(np.max(np.abs(_yaw_errors_deg(log.est_q[ok], log.q[ok]))))
    return out


def _error_step_max(log, sel: np.ndarray) -> float | None:
    """Largest change of the estimation error (3-D, m) from one tick to the next over the
    ticks ``sel``, each compared with the tick before it (so a step at a window's first
    tick — the fault's onset or end — counts): how far the estimate jumped."""
    if log.est_p is None:
        return None
    idx = np.flatnonzero(sel)
    idx = idx[idx > 0]
    e = log.est_p - log.p
    steps = e[idx] - e[idx - 1]
    steps = steps[np.all(np.isfinite(steps), axis=1)]
    return _max_norm(steps)


def _rmse(log, ref, sel: np.ndarray) -> float | None:
    if not sel.any():
        return None
    return pose_errors(log.p[sel], log.q[sel], ref.p[sel], ref.q[sel], "tracking")["tracking_position_rmse_m"]


def fault_metrics(log, trajectory, faults: tuple[Fault, ...], injector: FaultInjector | None,
                  config: FaultConfig = FaultConfig()) -> dict:
    """Flat JSON keys for a flight with ``faults`` (the lockstep driver's ``FlightLog`` ``log``).

    ``faults`` (list of dicts, each with ``affected``; a clock jump's with the link map's
    ``fc_clock_resets``), ``failsafe_events``, ``fc_final_mode``, and per fault
    ``i``: ``fault_<i>_tracking_position_rmse_m_during`` (fault onset to its end or the end
    of companion control) and ``_after`` (its end to the trajectory's end or the end of
    control; None when empty), ``fault_<i>_estimation_error_step_max_m_{during,after}``
    (the largest jump of the estimate, see ``_error_step_max``),
    ``fault_<i>_{tracking_position3d_max_m, tracking_yaw_max_deg, estimation_position3d_max_m,
    estimation_yaw_max_deg}`` over both windows, and ``fault_<i>_outcome``: ``hold`` /
    ``land`` (the FC's mode at the end
    of the run) if control ended while the fault was active — or after it, if no later
    fault had started — ``crash``, ``continue`` or ``degrade`` (see the module
    docstring), ``preempted`` if control had ended before the fault began.
    """
    end_control = log.control_end_tau if log.control_end_tau is not None else math.inf
    # Windows end where control ended (that tick excluded) or with the trajectory.
    stop = min(end_control - _EDGE, trajectory.duration + _EDGE)
    ref = trajectory.sample(np.clip(log.tau, 0.0, trajectory.duration))
    out: dict = {"faults": [], "failsafe_events": list(log.events), "fc_final_mode": log.fc_final_mode}
    for i, f in enumerate(faults):
        d = f.as_dict()
        d["affected"] = injector.affected[i] if injector is not None else None
        if f.kind == "fc_clock_jump" and injector is not None:
            d["fc_clock_resets"] = injector.fc_clock_resets
        out["faults"].append(d)
        during = (log.tau >= f.t - _EDGE) & (log.tau < min(f.end - _EDGE, stop))
        after = (log.tau >= f.end - _EDGE) & (log.tau < stop)
        both = during | after
        key = f"fault_{i}_"
        out[key + "tracking_position_rmse_m_during"] = _rmse(log, ref, during)
        out[key + "tracking_position_rmse_m_after"] = _rmse(log, ref, after)
        out[key + "estimation_error_step_max_m_during"] = _error_step_max(log, during)
        out[key + "estimation_error_step_max_m_after"] = _error_step_max(log, after)
        stats = _window_stats(log, ref, both)
        out.update({key + k: v for k, v in stats.items()})
        out[key + "outcome"] = _outcome(log, f, faults, end_control, stats, config)
    return out


def _outcome(log, f: Fault, faults: tuple[Fault, ...], end_control: float, stats: dict, config: FaultConfig) -> str:
    if end_control < f.t:
        return "preempted"
    later = [g.t for g in faults if f.t < g.t <= end_control]
    if math.isfinite(end_control) and (f.active(end_control) or not later):
        if log.crashed:
            return "crash"
        return "hold" if log.fc_final_mode == "hold" else "land"
    if log.crashed:
        return "crash"
    error, yaw = stats["tracking_position3d_max_m"], stats["estimation_yaw_max_deg"]
    if (error is not None and error > config.continue_error_m) or (yaw is not None and yaw > config.continue_yaw_deg):
        return "degrade"
    return "continue"
