"""The estimator service object: thread-safe, thesis semantics (``add_*``, ``state_at``).

Sensor threads call ``add_imu`` / ``add_gnss`` / ``add_mag`` / ``add_attitude`` as data
arrive; the control loop calls :meth:`Estimator.state` or :meth:`Estimator.state_at`. One
lock serialises everything (a fusion with re-propagation takes a few ms at most). Before
alignment the samples feed the :class:`~estimator.alignment.Aligner` and ``state()`` is
None.

Latencies in the config do not shift timestamps (links already stamp the time of validity,
DESIGN.md "Time"); they size the history so that the latest-arriving sensor still lands in
it.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from .alignment import AlignmentConfig, Aligner
from .ekf import ErrorStateEKF, InnovationGate, Nominal, NoiseParams, State
from .fusion import attitude, gnss, mag, velocity
from .history import DelayCompensatedFilter
from .magcal import MagCalibration
from .measurements import AttitudeSample, GnssFix, ImuSample, MagSample, NavState
from .presets import PRESETS, preset

KINDS = ("gnss", "gnss_velocity", "mag", "attitude")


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
    mag_declination_rad: float = field(default=0.0, metadata={"range": (-math.pi, math.pi)})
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
        self._mag_tolerance = config.mag_norm_tolerance if config.mag_calibration.fitted else None
        self._imu_count = self._imu_rejected = self._attitude_skipped = 0
        self._last_attitude_t = -math.inf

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
            if f.started:
                if not f.add_imu(float(sample.t), imu):
                    self._imu_rejected += 1
                return
            self._aligner.add_imu(float(sample.t), np.array(imu[:3]), np.array(imu[3:]))
            if self._aligner.ready():
                t, x, P = self._aligner.solve()
                f.start(t, imu, x, P)

    def add_gnss(self, fix: GnssFix) -> str:
        """Fuse a fix's position (and velocity where it has one); returns the position's
        outcome (see :meth:`DelayCompensatedFilter.fuse`), ``"aligning"`` before alignment."""
        with self._lock:
            if not self._filter.started:
                self._aligner.add_fix(fix)
                return "aligning"
            result = self._filter.fuse("gnss", fix.t, partial(gnss.innovation, fix=fix, lever_arm=self._lever,
                                                              noise=self._noise))
            if self.config.use_gnss_velocity and fix.velocity is not None:
                self._filter.fuse("gnss_velocity", fix.t, partial(
                    velocity.innovation, fix=fix, lever_arm=self._lever, noise=self._noise,
                    min_speed=self.config.gnss_velocity_min_speed_mps))
            return result

    def add_mag(self, sample: MagSample) -> str:
        """Fuse a magnetometer heading; returns the outcome."""
        with self._lock:
            if not self._filter.started:
                self._aligner.add_mag(float(sample.t), np.asarray(sample.field, dtype=float))
                return "aligning"
            if not self.config.use_mag:
                return "disabled"
            return self._filter.fuse("mag", sample.t, partial(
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
            return self._filter.fuse("attitude", sample.t, partial(attitude.innovation, sample=sample,
                                                                   noise=self._noise))

    def initialize(self, state: NavState, imu: ImuSample) -> None:
        """Start from a known state instead of aligning (replay, tests, in-air restart).
        ``state.covariance`` (15, 15) is required; ``imu`` is the sample at ``state.t``."""
        if state.covariance is None:
            raise ValueError("initialize needs state.covariance")
        x = tuple(np.concatenate([state.p, state.v, state.q, state.gyro_bias, state.accel_bias]).tolist())
        u = (*np.asarray(imu.gyro, dtype=float).tolist(), *np.asarray(imu.accel, dtype=float).tolist())
        with self._lock:
            self._filter.start(float(state.t), u, x, np.array(state.covariance, dtype=float))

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
        ``t``), extrapolated past the newest sample, None before the history or alignment."""
        with self._lock:
            if not self._filter.started:
                return None
            found = self._filter.state_at(float(t))
            return None if found is None else _nav_state(float(t), *found)

    def health(self) -> dict:
        """Counters per measurement kind (accepted, rejected, recovered, dropped, invalid,
        NIS statistics), IMU counts, history size and replay work."""
        with self._lock:
            f = self._filter
            return {
                "aligned": f.started,
                "t": f.newest.t if f.started else None,
                "imu_samples": self._imu_count,
                "imu_rejected": self._imu_rejected,
                "attitude_skipped": self._attitude_skipped,
                "history_nodes": len(f.nodes),
                "history_capacity": f.capacity,
                "replayed_steps": f.replayed_steps,
                **{kind: gate.stats() for kind, gate in f.gates.items()},
            }


def _nav_state(t: float, x: State, P: np.ndarray, imu: tuple) -> NavState:
    nom = Nominal(x, imu)
    return NavState(t=t, p=nom.p, v=nom.v, q=nom.q, omega=nom.omega, gyro_bias=nom.gyro_bias,
                    accel_bias=nom.accel_bias, covariance=P.copy())
