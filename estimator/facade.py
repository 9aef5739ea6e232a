"""The estimator service object: thread-safe, thesis semantics (``add_*``, ``state_at``).

Sensor threads call ``add_imu`` / ``add_gnss`` / ``add_mag`` / ``add_attitude`` as data
arrive; the control loop calls :meth:`Estimator.state` or :meth:`Estimator.state_at`. One
lock serialises everything (a fusion with re-propagation takes a few ms at most). Before
alignment the samples feed the :class:`~estimator.alignment.Aligner` and ``state()`` is
None.

Alignment needs no call: at rest (:mod:`.alignment`) or in motion from GNSS and the IMU
(:mod:`.initialization`), whichever is ready first; rest is refused while GNSS says the
vehicle moves. ``health()["alignment"]`` (and the log, on every change) say what it waits
for. A fix valid after the newest IMU sample is held until the IMU stream reaches it.

Latencies in the config do not shift timestamps (links already stamp the time of validity,
DESIGN.md "Time"); they size the history so that the latest-arriving sensor still lands in
it.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import re
import threading
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from .adaptation import AdaptationConfig, ImuNoiseMonitor, NoiseAdapter
from .alignment import AlignmentConfig, Aligner
from .ekf import DELTA_ZERO, N_ERR, ErrorStateEKF, Innovation, InnovationGate, Nominal, NoiseParams, State, integrate
from .fusion import attitude, gnss, mag, velocity
from .history import DelayCompensatedFilter
from .initialization import MotionAligner, MotionAlignmentConfig
from .magcal import MagCalibration
from .measurements import AttitudeSample, GnssFix, ImuSample, MagSample, NavState
from .presets import PRESETS, preset

log = logging.getLogger("estimator")

KINDS = ("gnss", "gnss_velocity", "mag", "attitude")
AID_SOURCES = {"gnss": "gnss_pos", "gnss_velocity": "gnss_vel", "mag": "mag_heading", "attitude": "fc_tilt"}
"""Measurement kind -> its name in ``health()["aid_sources"]`` (after PX4 EKF2's)."""

DEFAULT_DECLINATION_RAD = math.radians(2.5)
"""The one default magnetic declination (the simulated site's, as in config/estimator.toml):
set ``mag_declination_rad`` for a real site."""

_NUMBER = re.compile(r"-?\d+(\.\d+)?")

MAX_HELD_FIXES = 16
"""Fixes ahead of the IMU stream kept at most (a stalled IMU must not grow memory)."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything the estimator needs; SI units, radians.

    ``preset`` names the noise set (:mod:`estimator.presets`); ``noise`` overrides it
    entirely when given. ``*_latency_s``: how late each sensor's data arrive after their
    time of validity, at most (the history spans the largest plus ``history_margin_s``).
    ``filter_rate_hz``: filter nodes per second, the IMU samples between them integrated
    into one prediction (0: a node per sample). ``imu_rate_hz``: the rate asked of the FC;
    the history holds at most 4x that many nodes per second (a bound against floods; an
    FC may deliver another rate than asked). ``lever_arm_m``: GNSS antenna in body FLU.
    ``mag_declination_rad``: magnetic declination, east positive. ``attitude_interval_s``:
    FC attitude samples closer than this to the last fused one are skipped — the FC's errors
    are correlated over its own filter's time constant, so fusing all of them would count
    the same information many times.
    """

    preset: str = field(default="default", metadata={"choices": tuple(PRESETS)})
    noise: NoiseParams | None = None
    imu_rate_hz: float = field(default=400.0, metadata={"range": (10.0, 10000.0)})
    gnss_latency_s: float = field(default=0.0, metadata={"range": (0.0, 2.0)})
    mag_latency_s: float = field(default=0.0, metadata={"range": (0.0, 2.0)})
    attitude_latency_s: float = field(default=0.0, metadata={"range": (0.0, 2.0)})
    history_margin_s: float = field(default=0.1, metadata={"range": (0.0, 2.0)})
    filter_rate_hz: float = field(default=100.0, metadata={"range": (0.0, 10000.0)})
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_declination_rad: float = field(default=DEFAULT_DECLINATION_RAD, metadata={"range": (-math.pi, math.pi)})
    mag_calibration: MagCalibration = field(default_factory=MagCalibration)
    mag_norm_tolerance: float = field(default=0.25, metadata={"range": (0.01, 10.0)})
    use_mag: bool = True
    use_gnss_velocity: bool = True
    use_attitude: bool = True
    gnss_velocity_min_speed_mps: float = field(default=1.0, metadata={"range": (0.0, 100.0)})
    attitude_interval_s: float = field(default=0.04, metadata={"range": (0.0, 10.0)})
    gate_probability: float = field(default=0.9999, metadata={"range": (0.5, 1.0 - 1e-12)})
    recovery_rejections: int = field(default=10, metadata={"range": (1, 10000)})
    recovery_time_s: float = field(default=2.0, metadata={"range": (0.01, 600.0)})
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    motion_alignment: MotionAlignmentConfig = field(default_factory=MotionAlignmentConfig)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)

    @property
    def noise_params(self) -> NoiseParams:
        return self.noise if self.noise is not None else preset(self.preset)

    @property
    def history_horizon_s(self) -> float:
        """Time the history spans: the largest latency plus margin."""
        return max(self.gnss_latency_s, self.mag_latency_s, self.attitude_latency_s) + self.history_margin_s

    @property
    def history_capacity(self) -> int:
        """Most nodes kept, a bound against floods only: the horizon at 4x the IMU rate (or
        filter rate) asked for — FCs deliver other rates than asked (1000 Hz for 400),
        and the history is bounded by time, not by this."""
        return max(2, math.ceil(self.history_horizon_s * 4.0 * max(self.imu_rate_hz, self.filter_rate_hz)) + 1)


class Estimator:
    """Thread-safe delay-compensated EKF for RTK GNSS + magnetometer + FC IMU/attitude."""

    def __init__(self, config: EstimatorConfig | None = None):
        self.config = config = config or EstimatorConfig()
        self._lock = threading.Lock()
        noise = config.noise_params
        self._noise = noise
        self._lever = np.asarray(config.lever_arm_m, dtype=float)
        gates = {k: InnovationGate(config.gate_probability, config.recovery_rejections, config.recovery_time_s)
                 for k in KINDS}
        period = 1.0 / config.filter_rate_hz if config.filter_rate_hz > 0.0 else 0.0
        self._filter = DelayCompensatedFilter(ErrorStateEKF(noise), config.history_horizon_s, config.history_capacity,
                                              gates, period)
        self._aligner = Aligner(config.alignment, noise, self._lever, config.mag_calibration,
                                config.mag_declination_rad, require_mag=config.use_mag)
        max_latency = max(config.gnss_latency_s, config.mag_latency_s, config.attitude_latency_s)
        # The motion fit weighs with the configured (floor) densities, not the measured
        # vibration: its own variance factor sizes the start covariance (see initialization).
        self._motion = MotionAligner(config.motion_alignment, noise, self._lever, config.mag_calibration,
                                     config.mag_declination_rad, config.use_mag, max_latency)
        self._adapter = NoiseAdapter(config.adaptation)
        self._imu_monitor = ImuNoiseMonitor(config.adaptation.imu_noise_time_constant_s)
        self._mag_tolerance = config.mag_norm_tolerance if config.mag_calibration.fitted else None
        self._imu_count = self._imu_rejected = self._attitude_skipped = 0
        self._last_attitude_t = -math.inf
        self._held: list[GnssFix] = []
        self._held_dropped = 0
        self._aid = {name: _aid_status() for name in AID_SOURCES.values()}
        self._alignment = {"mode": None, "t": None, "waiting_for": "IMU samples and a GNSS fix"}
        self._waiting_reason = ""

    # --- inputs -------------------------------------------------------------------------

    def add(self, sample: ImuSample | GnssFix | MagSample | AttitudeSample) -> str | None:
        """Any measurement, dispatched on its type to the ``add_*`` below."""
        if isinstance(sample, ImuSample):
            return self.add_imu(sample)
        if isinstance(sample, GnssFix):
            return self.add_gnss(sample)
        if isinstance(sample, MagSample):
            return self.add_mag(sample)
        if isinstance(sample, AttitudeSample):
            return self.add_attitude(sample)
        raise TypeError(f"not a measurement: {type(sample).__name__}")

    def add_imu(self, sample: ImuSample) -> None:
        """Predict to the sample's time (or collect it for alignment)."""
        imu = (*np.asarray(sample.gyro, dtype=float).tolist(), *np.asarray(sample.accel, dtype=float).tolist())
        if not all(map(math.isfinite, imu)):
            self._imu_rejected += 1
            return
        with self._lock:
            self._imu_count += 1
            f = self._filter
            t = float(sample.t)
            if self.config.adaptation.measure_imu_noise:
                self._imu_monitor.add(t, imu)
                if self._imu_count % 16 == 0:
                    self._update_imu_noise()
            if f.started:
                if not f.add_imu(t, imu):
                    self._imu_rejected += 1
                while self._held and self._held[0].t <= f.newest_t:
                    self._fuse_gnss(self._held.pop(0))
                return
            gyro, accel = np.array(imu[:3]), np.array(imu[3:])
            self._aligner.add_imu(t, gyro, accel)
            self._motion.add_imu(t, gyro, accel)
            if self._aligner.ready():
                t, x, P = self._aligner.solve()
                f.start(t, imu, x, P)
                self._on_aligned("rest", t, "the IMU still for the rest window, GNSS not moving")
            else:
                self._try_motion()

    def _update_imu_noise(self) -> None:
        """Apply the measured IMU densities (never below the configured ones) when they
        moved by more than the update ratio."""
        measured = self._imu_monitor.densities()
        if measured is None:
            return
        base, now = self._noise, self._filter.core.noise
        gyro, accel = max(base.gyro_noise, measured[0]), max(base.accel_noise, measured[1])
        ratio = self.config.adaptation.imu_noise_update_ratio
        if max(gyro / now.gyro_noise, now.gyro_noise / gyro, accel / now.accel_noise, now.accel_noise / accel) > ratio:
            noise = dataclasses.replace(base, gyro_noise=gyro, accel_noise=accel)
            self._filter.core.set_noise(noise)

    def _try_motion(self) -> None:
        """Start from the in-motion fit if it is ready; else note what it waits for."""
        sol = self._motion.solve()
        if sol is None:
            waiting = f"rest: {self._aligner.waiting_for()}; motion: {self._motion.status}"
            # Logged when the reason changes, not its numbers (they change with every fix).
            reason = _NUMBER.sub("#", waiting)
            if reason != self._waiting_reason:
                self._waiting_reason = reason
                log.info("estimator aligning, waiting for %s", waiting)
            self._alignment["waiting_for"] = waiting
            return
        samples = self._motion.imu_from(sol.t)
        f = self._filter
        f.start(sol.t, samples[0][1], sol.x, sol.P)
        for t, u in samples[1:]:
            f.add_imu(t, u)
        # Fixes after the fitted window are fused as usual (held if the IMU is not there yet).
        self._held = [fix for fix in self._motion.fixes_after(sol.t_last_fix)]
        while self._held and self._held[0].t <= f.newest_t:
            self._fuse_gnss(self._held.pop(0))
        self._on_aligned("motion", sol.t, f"GNSS + IMU fit, heading sigma {math.degrees(sol.heading_sigma):.1f} deg, "
                                          f"reduced chi2 {sol.reduced_chi2:.2f}")

    def _on_aligned(self, mode: str, t: float, how: str) -> None:
        self._alignment = {"mode": mode, "t": t, "waiting_for": None, "how": how}
        log.info("estimator aligned (%s) at t=%.3f: %s", mode, t, how)

    def add_gnss(self, fix: GnssFix) -> str:
        """Fuse a fix's position (and velocity where it has one); returns the position's
        outcome (see :meth:`DelayCompensatedFilter.fuse`), ``"aligning"`` before alignment."""
        with self._lock:
            if not self._filter.started:
                self._aligner.add_fix(fix)
                self._motion.add_fix(fix)
                self._try_motion()
                return "aligning"
            if fix.t > self._filter.newest_t:
                # Valid after the newest IMU sample: held until the IMU reaches it, not
                # fused on an extrapolation.
                self._held.append(fix)
                self._held.sort(key=lambda h: h.t)
                if len(self._held) > MAX_HELD_FIXES:
                    del self._held[0]
                    self._held_dropped += 1
                return "held"
            return self._fuse_gnss(fix)

    def _fuse_gnss(self, fix: GnssFix) -> str:
        result = self._fuse("gnss", fix.t, partial(gnss.innovation, fix=fix, lever_arm=self._lever,
                                                   noise=self._noise))
        if self.config.use_gnss_velocity and fix.velocity is not None:
            self._fuse("gnss_velocity", fix.t, partial(
                velocity.innovation, fix=fix, lever_arm=self._lever, noise=self._noise,
                min_speed=self.config.gnss_velocity_min_speed_mps))
        return result

    def _fuse(self, kind: str, t: float, build) -> str:
        """Fuse through the history, then record the aid-source status of the measurement's
        first fusion and (GNSS position) adapt the process noise on its NIS."""
        first: list[Innovation | None] = []

        def capture(nom, dt):
            inn = build(nom, dt)
            if not first:
                first.append(inn)
            return inn

        result = self._filter.fuse(kind, t, capture)
        inn = first[0] if first else None
        status = self._aid[AID_SOURCES[kind]]
        status["time_last_measurement"] = t
        status["result"] = result
        if inn is not None and inn.S is not None:
            threshold = self._filter.gates[kind].threshold(len(inn.residual))
            status.update(innovation=inn.residual.tolist(), innovation_variance=np.diag(inn.S).tolist(),
                          test_ratio=inn.nis / threshold, fused=result in ("accepted", "recovered"))
            if status["fused"]:
                status["time_last_fuse"] = t
            if kind == "gnss":
                self._filter.core.q_scale = self._adapter.update(inn.nis, len(inn.residual), threshold)
        else:
            status["fused"] = False
        return result

    def add_mag(self, sample: MagSample) -> str:
        """Fuse a magnetometer heading; returns the outcome."""
        with self._lock:
            if not self._filter.started:
                self._aligner.add_mag(float(sample.t), np.asarray(sample.field, dtype=float))
                self._motion.add_mag(float(sample.t), np.asarray(sample.field, dtype=float))
                return "aligning"
            if not self.config.use_mag:
                return "disabled"
            return self._fuse("mag", sample.t, partial(
                mag.innovation, sample=sample, calibration=self.config.mag_calibration,
                declination=self.config.mag_declination_rad, noise=self._noise,
                norm_tolerance=self._mag_tolerance))

    def add_attitude(self, sample: AttitudeSample) -> str:
        """Fuse the FC's roll/pitch (decimated to ``attitude_interval_s``); returns the outcome."""
        with self._lock:
            if not self._filter.started or not self.config.use_attitude:
                return "aligning" if not self._filter.started else "disabled"
            if abs(sample.t - self._last_attitude_t) < self.config.attitude_interval_s:
                self._attitude_skipped += 1
                return "skipped"
            self._last_attitude_t = sample.t
            return self._fuse("attitude", sample.t, partial(attitude.innovation, sample=sample,
                                                                   noise=self._noise))

    def initialize(self, state: NavState, imu: ImuSample) -> None:
        """Start from a known state instead of aligning (replay, tests, in-air restart).
        ``state.covariance`` (15, 15) is required, in the error-state order
        ``[δp, δθ, δv, δb_g, δb_a]`` — not the state's (p, v, q) order: index it with the
        named blocks of :class:`~estimator.measurements.ErrorBlock`, or build it with
        :func:`~estimator.measurements.error_covariance`. ``imu`` is the sample at
        ``state.t``."""
        if state.covariance is None:
            raise ValueError("initialize needs state.covariance (see error_covariance)")
        if np.shape(state.covariance) != (N_ERR, N_ERR):
            raise ValueError(f"initialize needs a ({N_ERR}, {N_ERR}) covariance, got {np.shape(state.covariance)}")
        x = tuple(np.concatenate([state.p, state.v, state.q, state.gyro_bias, state.accel_bias]).tolist())
        u = (*np.asarray(imu.gyro, dtype=float).tolist(), *np.asarray(imu.accel, dtype=float).tolist())
        with self._lock:
            self._filter.start(float(state.t), u, x, np.array(state.covariance, dtype=float))
            self._on_aligned("initialize", float(state.t), "initialize() called")

    # --- outputs ------------------------------------------------------------------------

    @property
    def aligned(self) -> bool:
        with self._lock:
            return self._filter.started

    def state(self) -> NavState | None:
        """The newest estimate (at the newest IMU sample), None before alignment."""
        with self._lock:
            if not self._filter.started:
                return None
            return _nav_state(*self._filter.latest())

    def state_at(self, t: float) -> NavState | None:
        """The estimate at time ``t``: from the history (propagated from the node before
        ``t``), extrapolated past the newest sample, None before the history or alignment.
        Held fixes (valid after the newest IMU sample, up to ``t``) are fused into the
        extrapolation at their own times — into this answer only; the filter fuses them
        when the IMU stream reaches them."""
        with self._lock:
            if not self._filter.started:
                return None
            t = float(t)
            f = self._filter
            t_cur, x, P, imu = f.latest()
            if not self._held or t <= t_cur or self._held[0].t > t:
                found = f.state_at(t)
                return None if found is None else _nav_state(t, *found)
            core = f.core
            for fix in self._held:
                if fix.t > t:
                    break
                if fix.t > t_cur:
                    x, P = core.predict(x, P, integrate(DELTA_ZERO, imu, imu, fix.t - t_cur))
                    t_cur = fix.t
                inn = gnss.innovation(Nominal(x, imu), 0.0, fix=fix, lever_arm=self._lever, noise=self._noise)
                if inn is not None:
                    x, P, _, _ = core.correct(x, P, inn, f.gates["gnss"].threshold(len(inn.residual)))
            if t > t_cur:
                x, P = core.predict(x, P, integrate(DELTA_ZERO, imu, imu, t - t_cur))
            return _nav_state(t, x, P, imu)

    def health(self) -> dict:
        """Counters per measurement kind (accepted, rejected, recovered, dropped, invalid,
        NIS statistics), IMU counts, history size and replay work; ``alignment`` (mode, or
        what it waits for); ``aid_sources`` per source (``gnss_pos``, ``gnss_vel``,
        ``mag_heading``, ``fc_tilt``): last innovation, innovation variance, test ratio
        (NIS / gate threshold, > 1 rejected), fused, times of the last measurement and of
        the last fusion (failsafes should use ``time_last_fuse``); ``adaptation``
        (process-noise scale, recent NIS/dof) and ``diverged`` (from the NIS, not σ)."""
        with self._lock:
            f = self._filter
            return {
                "aligned": f.started,
                "t": f.newest_t if f.started else None,
                "imu_samples": self._imu_count,
                "imu_rejected": self._imu_rejected,
                "attitude_skipped": self._attitude_skipped,
                "history_nodes": len(f.nodes),
                "history_capacity": f.capacity,
                "replayed_steps": f.replayed_steps,
                "gnss_held": len(self._held),
                "gnss_held_dropped": self._held_dropped,
                "alignment": dict(self._alignment),
                "aid_sources": {name: dict(v) for name, v in self._aid.items()},
                "adaptation": {**self._adapter.status(), "gyro_noise": f.core.noise.gyro_noise,
                               "accel_noise": f.core.noise.accel_noise},
                "diverged": self._adapter.diverged,
                **{kind: gate.stats() for kind, gate in f.gates.items()},
            }


def _aid_status() -> dict:
    return {"innovation": None, "innovation_variance": None, "test_ratio": float("nan"), "fused": False,
            "result": None, "time_last_measurement": None, "time_last_fuse": None}


def _nav_state(t: float, x: State, P: np.ndarray, imu: tuple) -> NavState:
    nom = Nominal(x, imu)
    return NavState(t=t, p=nom.p, v=nom.v, q=nom.q, omega=nom.omega, gyro_bias=nom.gyro_bias,
                    accel_bias=nom.accel_bias, covariance=P.copy())
