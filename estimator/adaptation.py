"""Online noise adaptation: the IMU's white noise measured from its own samples, the
process noise matched to the innovations, and divergence detected from them.

IMU noise from the data: a datasheet's density is the sensor at rest; on a multirotor the
propellers add vibration many times larger (the Xsens DOT on a Phantom 4 measures
0.1-0.4 m/s²/√Hz against a datasheet-grade 5e-3). :class:`ImuNoiseMonitor` estimates each
sensor's per-sample white noise from second differences of the stream,
``σ² = E[(u_{k+1} - 2u_k + u_{k-1})²] / 6`` (exact for white noise; the true motion's share is
its snap times dt², negligible at IMU rates), averaged over a few seconds, and the filter
uses ``max(configured, measured)`` as its density (``σ / √rate``): the configured value is the
floor a quiet sensor never goes below.

Covariance matching on the GNSS position NIS: for a consistent filter ``E[NIS/dof] = 1``.
A vibrating IMU is noisier than any datasheet, so its innovations run larger than the
filter predicts; one that is quieter than configured runs smaller. The process noise is
scaled by ``λ``, adapted by stochastic approximation in log space,
``log λ += gain (min(NIS/dof, clip) - 1)``, whose fixed point is exactly ``E[NIS/dof] = 1``
(within the bounds). The clip (the gate's own threshold per dof) keeps one glitch from
moving ``λ`` by more than a factor ``exp(gain · clip)`` (×1.8 at the defaults), while a run of
rejected fixes — the signature of a filter whose Q is too small — raises ``λ`` by that
factor per fix. Stepping by the whole excess of a persistent run was tried and dropped: a
lasting 5 m GNSS offset (a measurement fault, not process noise) then blew the position σ
past the service's divergence limit before the gate's recovery could believe the offset.

Divergence is judged on the same statistic, smoothed: the filter is declared diverged
when the NIS/dof averaged over the last ``window`` fusions stays above ``diverged_nis``
(the σ of the covariance alone cannot see it: a diverged filter is confidently wrong).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class AdaptationConfig:
    """``enabled``: adapt the process noise; ``gain``: step in log λ per unit of NIS/dof
    excess; ``measure_imu_noise``: take the IMU densities from the stream
    (:class:`ImuNoiseMonitor`), averaged over ``imu_noise_time_constant_s``, re-applied when
    they change by more than ``imu_noise_update_ratio``; ``min_scale``/``max_scale``: bounds of λ; ``window``: fusions averaged for the
    divergence test; ``diverged_nis``: its threshold on mean NIS/dof."""

    enabled: bool = True
    measure_imu_noise: bool = True
    imu_noise_time_constant_s: float = field(default=2.0, metadata={"range": (0.01, 600.0)})
    imu_noise_update_ratio: float = field(default=1.1, metadata={"range": (1.0, 100.0)})
    gain: float = field(default=0.1, metadata={"range": (0.0, 1.0)})
    min_scale: float = field(default=0.1, metadata={"range": (1e-6, 1.0)})
    max_scale: float = field(default=1e4, metadata={"range": (1.0, 1e8)})
    window: int = field(default=10, metadata={"range": (1, 10000)})
    diverged_nis: float = field(default=10.0, metadata={"range": (1.0, 1e6)})


class NoiseAdapter:
    """λ and the smoothed NIS of one measurement stream (GNSS position)."""

    def __init__(self, config: AdaptationConfig):
        self.config = config
        self.scale = 1.0
        self._log_scale = 0.0
        self._recent: list[float] = []
        self.updates = 0

    def update(self, nis: float, dof: int, threshold: float) -> float:
        """Take one fusion's NIS (accepted or rejected) and its gate threshold; returns λ."""
        if not math.isfinite(nis):
            return self.scale
        c = self.config
        ratio = nis / dof
        self._recent.append(ratio)
        del self._recent[:-c.window]
        self.updates += 1
        if c.enabled:
            self._log_scale += c.gain * (min(ratio, threshold / dof) - 1.0)
            self._log_scale = min(max(self._log_scale, math.log(c.min_scale)), math.log(c.max_scale))
            self.scale = math.exp(self._log_scale)
        return self.scale

    @property
    def mean_nis(self) -> float:
        return sum(self._recent) / len(self._recent) if self._recent else float("nan")

    @property
    def diverged(self) -> bool:
        return len(self._recent) >= self.config.window and self.mean_nis > self.config.diverged_nis

    def status(self) -> dict:
        return {"process_noise_scale": self.scale, "recent_nis_per_dof": self.mean_nis,
                "diverged": self.diverged, "updates": self.updates}


class ImuNoiseMonitor:
    """Per-sample white noise of the gyro and the accelerometer, from second differences
    of the stream (one triple of consecutive samples in every ``stride``: a statistic needs
    no more, and this runs in the IMU path), exponentially averaged over
    ``time_constant`` s; densities on request."""

    def __init__(self, time_constant: float, stride: int = 4):
        self.time_constant, self.stride = time_constant, stride
        self._u1: tuple | None = None  # the previous two samples
        self._u0: tuple | None = None
        self._t_prev = math.nan
        self._n = 0
        self._var = [math.nan, math.nan]  # (gyro, accel) per-sample variance, mean over axes
        self._dt = math.nan

    def add(self, t: float, imu: tuple) -> None:
        """One IMU sample (6-tuple); samples must come in time order."""
        dt = t - self._t_prev
        if dt <= 0.0:  # a repeated or older stamp is no new sample (NaN: the first one)
            return
        self._t_prev = t
        u0, u1, self._u0, self._u1 = self._u0, self._u1, self._u1, imu
        self._n += 1
        if u0 is None or self._n % self.stride:
            return
        a0, a1, a2, a3, a4, a5 = u0
        b0, b1, b2, b3, b4, b5 = u1
        c0, c1, c2, c3, c4, c5 = imu
        g = ((c0 - 2.0 * b0 + a0) ** 2 + (c1 - 2.0 * b1 + a1) ** 2 + (c2 - 2.0 * b2 + a2) ** 2) / 18.0
        acc = ((c3 - 2.0 * b3 + a3) ** 2 + (c4 - 2.0 * b4 + a4) ** 2 + (c5 - 2.0 * b5 + a5) ** 2) / 18.0
        if math.isnan(self._var[0]):
            self._var, self._dt = [g, acc], dt
            return
        k = min(1.0, self.stride * dt / self.time_constant)
        self._var[0] += k * (g - self._var[0])
        self._var[1] += k * (acc - self._var[1])
        self._dt += 0.05 * (dt - self._dt)

    def densities(self) -> tuple[float, float] | None:
        """``(gyro rad/s/√Hz, accel m/s²/√Hz)`` white-noise densities, None before data."""
        if math.isnan(self._var[0]):
            return None
        return math.sqrt(self._var[0] * self._dt), math.sqrt(self._var[1] * self._dt)
