"""Sensor models: IMU, the FC's attitude estimate, RTK GNSS, magnetometer.

Each sensor has its own config, its own random stream and a fixed rate; ``measure`` turns
truth rows (``sitl.world`` row layout) sampled at its times of validity into measurement
objects, vectorised over the batch. Noise is pre-drawn in fixed-size blocks, so a seed gives
the same noise sequence however the simulation is chunked. Delivery at ``t + latency`` is
the vehicle's job.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator import quaternion as quat
from estimator.geodesy import LocalFrame
from estimator.measurements import AttitudeSample, FixQuality, GnssFix, ImuSample, MagSample
from offboard.model import GRAVITY

from .world import ROW_SPECIFIC_FORCE, P, Q, V, W

_IDENTITY3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class NormalBlocks:
    """A stream of standard-normal rows of ``width``, drawn ``block`` rows per rng call."""

    def __init__(self, rng: np.random.Generator, width: int, block: int = 4096) -> None:
        self._rng = rng
        self._width = width
        self._block = block
        self._buf = np.empty((0, width))
        self._i = 0

    def peek(self, n: int) -> np.ndarray:
        """The next ``n`` rows (n, width) without consuming them."""
        while self._buf.shape[0] - self._i < n:
            fresh = self._rng.standard_normal((self._block, self._width))
            self._buf = np.concatenate([self._buf[self._i :], fresh])
            self._i = 0
        return self._buf[self._i : self._i + n]

    def consume(self, n: int) -> None:
        self._i += n

    def take(self, n: int) -> np.ndarray:
        rows = self.peek(n)
        self.consume(n)
        return rows


@dataclass(frozen=True)
class ImuConfig:
    """FC IMU (thesis Table 8 noise, 400 Hz stream). Bias random walks per √s."""

    rate_hz: float = field(default=400.0, metadata={"range": (1.0, 2000.0), "unit": "Hz"})
    gyro_noise: float = field(default=np.radians(1.0), metadata={"range": (0.0, 1.0), "unit": "rad/s"})
    accel_noise: float = field(default=0.1, metadata={"range": (0.0, 10.0), "unit": "m/s^2"})
    gyro_bias_walk: float = field(default=1e-4, metadata={"range": (0.0, 0.1), "unit": "rad/s/sqrt(s)"})
    accel_bias_walk: float = field(default=1e-3, metadata={"range": (0.0, 1.0), "unit": "m/s^2/sqrt(s)"})
    gyro_bias: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"range": (-1.0, 1.0), "unit": "rad/s"})
    accel_bias: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"range": (-5.0, 5.0), "unit": "m/s^2"})
    saturate: bool = True
    gyro_range: float = field(default=np.radians(2000.0), metadata={"range": (1.0, 100.0), "unit": "rad/s"})
    accel_range: float = field(default=16.0 * GRAVITY, metadata={"range": (10.0, 2000.0), "unit": "m/s^2"})
    latency: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})


class ImuSensor:
    def __init__(self, config: ImuConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rate_hz = config.rate_hz
        self.latency = config.latency
        self._noise = NormalBlocks(rng, 12)
        self.gyro_bias = np.array(config.gyro_bias, dtype=float)
        self.accel_bias = np.array(config.accel_bias, dtype=float)

    def measure(self, t: np.ndarray, rows: np.ndarray) -> list[ImuSample]:
        c = self.config
        n = self._noise.take(len(t))
        sq = np.sqrt(1.0 / c.rate_hz)
        bg = self.gyro_bias + np.cumsum(c.gyro_bias_walk * sq * n[:, 6:9], axis=0)
        ba = self.accel_bias + np.cumsum(c.accel_bias_walk * sq * n[:, 9:12], axis=0)
        self.gyro_bias, self.accel_bias = bg[-1].copy(), ba[-1].copy()
        gyro = rows[:, W] + bg + c.gyro_noise * n[:, 0:3]
        accel = rows[:, ROW_SPECIFIC_FORCE] + ba + c.accel_noise * n[:, 3:6]
        if c.saturate:
            gyro = np.clip(gyro, -c.gyro_range, c.gyro_range)
            accel = np.clip(accel, -c.accel_range, c.accel_range)
        return [ImuSample(float(ti), g, a) for ti, g, a in zip(t, gyro, accel)]


@dataclass(frozen=True)
class AttitudeConfig:
    """The FC's attitude estimate as ATTITUDE_QUATERNION streams it: truth rotated by a
    world-frame error = white noise + optional first-order Gauss-Markov drift."""

    rate_hz: float = field(default=100.0, metadata={"range": (1.0, 1000.0), "unit": "Hz"})
    noise: float = field(default=np.radians(0.5), metadata={"range": (0.0, 0.5), "unit": "rad"})
    drift: float = field(default=0.0, metadata={"range": (0.0, 0.5), "unit": "rad"})
    drift_time_constant: float = field(default=20.0, metadata={"range": (0.01, 1e4), "unit": "s"})
    latency: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})


class AttitudeSensor:
    def __init__(self, config: AttitudeConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rate_hz = config.rate_hz
        self.latency = config.latency
        self._noise = NormalBlocks(rng, 6)
        # Start the drift in its stationary distribution, so no warm-up is special.
        self._drift = config.drift * self._noise.take(1)[0, 3:6]
        self._phi = np.exp(-1.0 / (config.rate_hz * config.drift_time_constant))
        self._sigma = float(np.hypot(config.noise, config.drift))

    def measure(self, t: np.ndarray, rows: np.ndarray) -> list[AttitudeSample]:
        c = self.config
        n = self._noise.take(len(t))
        drive = c.drift * np.sqrt(1.0 - self._phi**2) * n[:, 3:6]
        drift = np.empty((len(t), 3))
        for k in range(len(t)):
            self._drift = self._phi * self._drift + drive[k]
            drift[k] = self._drift
        err = quat.exp(c.noise * n[:, 0:3] + drift)
        q = quat.normalize(quat.multiply(err, rows[:, Q]))
        return [AttitudeSample(float(ti), qi, self._sigma) for ti, qi in zip(t, q)]


@dataclass(frozen=True)
class GnssConfig:
    """RTK receiver: antenna fix through WGS-84 around a fixed origin, plus horizontal
    velocity. ``reported_sigma_scale`` scales the true noise into what GST reports."""

    rate_hz: float = field(default=5.0, metadata={"range": (0.1, 100.0), "unit": "Hz"})
    noise: tuple[float, float, float] = field(default=(0.01, 0.01, 0.01), metadata={"range": (0.0, 100.0), "unit": "m"})
    velocity_noise: float = field(default=0.05, metadata={"range": (0.0, 10.0), "unit": "m/s"})
    latency: float = field(default=0.0, metadata={"range": (0.0, 2.0), "unit": "s"})
    fix_quality: int = field(default=int(FixQuality.RTK_FIXED), metadata={"range": (0, 6)})
    reported_sigma_scale: float = field(default=1.0, metadata={"range": (0.01, 100.0), "unit": ""})
    satellites: int = field(default=20, metadata={"range": (0, 64)})
    lever_arm: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"range": (-5.0, 5.0), "unit": "m"})
    origin_lat_deg: float = field(default=47.3977, metadata={"range": (-90.0, 90.0), "unit": "deg"})
    origin_lon_deg: float = field(default=8.5456, metadata={"range": (-180.0, 180.0), "unit": "deg"})
    origin_height: float = field(default=488.0, metadata={"range": (-500.0, 10000.0), "unit": "m"})

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame.from_degrees(self.origin_lat_deg, self.origin_lon_deg, self.origin_height)


class GnssSensor:
    def __init__(self, config: GnssConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rate_hz = config.rate_hz
        self.latency = config.latency
        self.frame = config.frame
        self._noise = NormalBlocks(rng, 5)
        self._sigma = np.array(config.noise, dtype=float)
        self._lever = np.array(config.lever_arm, dtype=float)

    def measure(self, t: np.ndarray, rows: np.ndarray) -> list[GnssFix]:
        c = self.config
        n = self._noise.take(len(t))
        q = rows[:, Q]
        antenna = rows[:, P] + quat.rotate(q, np.broadcast_to(self._lever, (len(t), 3)))
        v_antenna = rows[:, V] + quat.rotate(q, np.cross(rows[:, W], self._lever))
        lla = self.frame.to_geodetic(antenna + self._sigma * n[:, 0:3])
        # Back through geodesy, as a receiver's lat/lon/h would arrive.
        enu = self.frame.to_enu(lla)
        vel = v_antenna[:, 0:2] + c.velocity_noise * n[:, 3:5]
        reported = c.reported_sigma_scale * self._sigma
        quality = FixQuality(c.fix_quality)
        return [
            GnssFix(float(ti), pos, reported, quality, velocity=vi, velocity_sigma=c.velocity_noise,
                    lla=li, satellites=c.satellites)
            for ti, pos, vi, li in zip(t, enu, vel, lla)
        ]


@dataclass(frozen=True)
class MagConfig:
    """Magnetometer: earth field of ``magnitude`` from inclination (down positive) and
    declination (east of north), distorted as ``soft_iron @ m_body + hard_iron``, body FLU."""

    rate_hz: float = field(default=1.0 / 0.44, metadata={"range": (0.1, 1000.0), "unit": "Hz"})
    noise: float = field(default=0.05, metadata={"range": (0.0, 10.0), "unit": "field"})
    inclination: float = field(default=np.radians(63.0), metadata={"range": (-np.pi / 2, np.pi / 2), "unit": "rad"})
    declination: float = field(default=np.radians(2.5), metadata={"range": (-np.pi, np.pi), "unit": "rad"})
    magnitude: float = field(default=1.0, metadata={"range": (1e-9, 1e6), "unit": "field"})
    hard_iron: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"range": (-1e6, 1e6), "unit": "field"})
    soft_iron: tuple[tuple[float, float, float], ...] = field(default=_IDENTITY3, metadata={"range": (-10.0, 10.0), "unit": ""})
    latency: float = field(default=0.0, metadata={"range": (0.0, 1.0), "unit": "s"})

    @property
    def earth_field(self) -> np.ndarray:
        """Field in world ENU, (3,)."""
        ci = np.cos(self.inclination)
        return self.magnitude * np.array(
            [ci * np.sin(self.declination), ci * np.cos(self.declination), -np.sin(self.inclination)]
        )


class MagSensor:
    def __init__(self, config: MagConfig, rng: np.random.Generator) -> None:
        if np.shape(config.soft_iron) != (3, 3):
            raise ValueError(f"mag soft_iron must be 3x3, got shape {np.shape(config.soft_iron)}")
        self.config = config
        self.rate_hz = config.rate_hz
        self.latency = config.latency
        self._noise = NormalBlocks(rng, 3)
        self._field = config.earth_field
        self._soft = np.array(config.soft_iron, dtype=float)
        self._hard = np.array(config.hard_iron, dtype=float)

    def measure(self, t: np.ndarray, rows: np.ndarray) -> list[MagSample]:
        n = self._noise.take(len(t))
        body = quat.rotate_inverse(rows[:, Q], np.broadcast_to(self._field, (len(t), 3)))
        m = body @ self._soft.T + self._hard + self.config.noise * n
        return [MagSample(float(ti), mi) for ti, mi in zip(t, m)]


Sensor = ImuSensor | AttitudeSensor | GnssSensor | MagSensor
