"""Initial alignment from the first seconds of data, the vehicle at rest or hovering.

Tilt from the averaged accelerometer (at rest it measures +g along world up), gyro bias
from the averaged gyro, heading from the mean of every magnetometer sample taken since the
vehicle came to rest, tilt-compensated with that tilt, position from the latest fix (minus
the lever arm). Built as quaternions — a shortest-arc rotation onto the measured "up",
then a rotation about world z — so alignment works in any resting attitude, upside down
included.

"At rest" is a property of the window, not of single samples: at 1°/s of gyro noise a
per-sample threshold cannot tell a 10°/s wobble (a hover handover, a hand-held start) from
noise, and averaging over the wobble turns its rotation into gyro bias and its
accelerations into tilt. The window is at rest when every axis' spread around its mean is
below a threshold a little above the IMU's white noise (absolute, not the filter's noise
parameters: a preset may claim a quieter IMU than the real one, and must still align).

The initial covariance is what these averages are worth: the heading's σ is the
magnetometer's per sample over √n, the tilt's that of an unknown accelerometer bias seen
against g, and a tilt error turns into a heading error through the vertical field (the same
coupling as in :mod:`.fusion.mag`), so the two are correlated.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import quaternion as quat
from .ekf import BA, BG, GRAVITY, N_ERR, P_, TH, V, NoiseParams, State
from .fusion import gnss
from .magcal import MagCalibration
from .measurements import GnssFix


@dataclass(frozen=True)
class AlignmentConfig:
    """Alignment window, rest detection and the initial 1-σ uncertainties not derived
    from the data."""

    window_s: float = field(default=0.5, metadata={"range": (0.01, 60.0)})
    rest_gyro_std_rad_s: float = field(default=0.03, metadata={"range": (1e-5, 10.0)})
    rest_accel_std_m_s2: float = field(default=0.2, metadata={"range": (1e-4, 50.0)})
    rest_gyro_rad_s: float = field(default=0.05, metadata={"range": (1e-4, 10.0)})
    rest_accel_m_s2: float = field(default=1.0, metadata={"range": (0.01, 50.0)})
    sigma_velocity: float = field(default=0.1, metadata={"range": (1e-4, 100.0)})
    sigma_gyro_bias: float = field(default=math.radians(0.5), metadata={"range": (1e-6, 1.0)})
    sigma_accel_bias: float = field(default=0.2, metadata={"range": (1e-5, 10.0)})
    # GNSS says "moving" above this speed or 4 σ of its own speed estimate, whichever is
    # larger; rest is then refused however quiet the IMU looks (a noisy IMU's wide rest
    # limits otherwise passed at 3 m/s and started with v = 0).
    moving_speed_mps: float = field(default=0.3, metadata={"range": (0.01, 100.0)})


def up_to_world(up_body: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternion rotating the body vector ``up_body`` onto world +z."""
    u = up_body / np.linalg.norm(up_body)
    axis = np.cross(u, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), u[2]
    if s < 1e-9:  # already up, or exactly upside down: any horizontal axis will do
        return quat.IDENTITY.copy() if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    return quat.exp(axis / s * math.atan2(s, c))


class Aligner:
    """Collects rest data until an IMU window at rest, a fix and (if required) a mag
    sample taken at rest exist.

    ``rest_*_std_*`` bound each axis' spread over the window (about 1.7x and 2x the
    thesis IMU's 1°/s and 0.1 m/s² per sample), ``rest_gyro_rad_s`` the mean rate accepted
    as gyro bias (a slow steady turn has no spread), ``rest_accel_m_s2`` how far the mean
    specific force may be from g.
    """

    def __init__(self, config: AlignmentConfig, noise: NoiseParams, lever_arm: np.ndarray,
                 calibration: MagCalibration, declination: float, require_mag: bool):
        self.config, self.noise = config, noise
        self.lever_arm, self.calibration = lever_arm, calibration
        self.declination, self.require_mag = declination, require_mag
        self._t: list[float] = []
        self._imu: list[np.ndarray] = []
        self._fix: GnssFix | None = None
        self._mag: list[tuple[float, np.ndarray]] = []
        self._at_rest = False
        self._recent: list[GnssFix] = []
        self.gnss_speed = float("nan")
        self.gnss_moving = False

    def add_imu(self, t: float, gyro: np.ndarray, accel: np.ndarray) -> None:
        self._t.append(t)
        self._imu.append(np.concatenate([gyro, accel]))
        if len(self._t) > 1 and self._t[-1] - self._t[1] >= self.config.window_s:
            del self._t[0], self._imu[0]
        self._at_rest = self._window_full() and self._quiet()
        if self._window_full() and not self._at_rest:
            # The motion was at the window's start at the latest: samples up to it are void.
            self._mag = [(tm, m) for tm, m in self._mag if tm > self._t[0]]

    def _window_full(self) -> bool:
        return len(self._t) > 1 and self._t[-1] - self._t[0] >= 0.99 * self.config.window_s

    def _quiet(self) -> bool:
        c = self.config
        w = np.array(self._imu)
        mean = w.mean(axis=0)
        # A noisier IMU than the configured limits assume still rests: never demand less
        # spread than 1.5x the per-sample white noise of the filter's own IMU model (the
        # spread of a 0.5 s window of white noise is within a few % of σ).
        rate = (len(self._t) - 1) / (self._t[-1] - self._t[0])
        sigma = np.array([self.noise.gyro_noise, self.noise.accel_noise]) * math.sqrt(rate)
        spread = np.maximum([c.rest_gyro_std_rad_s, c.rest_accel_std_m_s2], 1.5 * sigma)
        # The mean rate is taken as gyro bias with the prior widened by its standard error
        # (see solve), so the rest limit may widen by as much, not more.
        mean_rate = max(c.rest_gyro_rad_s, 4.0 * sigma[0] * math.sqrt(3.0 / len(w)))
        return bool(np.all(w.std(axis=0) <= np.repeat(spread, 3))
                    and np.linalg.norm(mean[:3]) <= mean_rate
                    and abs(np.linalg.norm(mean[3:]) - GRAVITY) <= c.rest_accel_m_s2)

    def add_fix(self, fix: GnssFix) -> None:
        s = gnss.sigma(fix, self.noise)
        if s is None:
            return
        self._fix = fix
        # Speed over the longest baseline within a second (2 cm fixes 0.2 s apart alone
        # would be ±0.2 m/s of noise).
        self._recent = [f for f in self._recent if 0.0 < fix.t - f.t <= 1.0]
        prev = self._recent[0] if self._recent else None
        self._recent.append(fix)
        speed, sigma = math.nan, math.inf
        if fix.velocity is not None and np.all(np.isfinite(fix.velocity)):
            speed, sigma = float(np.hypot(*fix.velocity)), max(fix.velocity_sigma or 0.0, self.noise.gnss_velocity_sigma)
        elif prev is not None:
            dt = fix.t - prev.t
            speed = float(np.linalg.norm(np.asarray(fix.position[:2]) - np.asarray(prev.position[:2]))) / dt
            sigma = float(np.hypot(s[0], s[1])) * math.sqrt(2.0) / dt
        if math.isfinite(speed):
            self.gnss_speed = speed
            self.gnss_moving = speed > max(self.config.moving_speed_mps, 4.0 * sigma)

    def add_mag(self, t: float, field_raw: np.ndarray) -> None:
        self._mag.append((t, self.calibration.apply(field_raw)))

    def ready(self) -> bool:
        return (self._at_rest and self._fix is not None and not self.gnss_moving
                and (bool(self._mag) or not self.require_mag))

    def waiting_for(self) -> str:
        """What rest alignment still needs, in words."""
        if self._fix is None:
            return "a valid GNSS fix"
        if self.gnss_moving:
            return f"rest refused: GNSS says moving at {self.gnss_speed:.2f} m/s"
        if not self._at_rest:
            return "the IMU to be still for the rest window"
        if self.require_mag and not self._mag:
            return "a magnetometer sample at rest"
        return "nothing"

    def solve(self) -> tuple[float, State, np.ndarray]:
        """``(t, x, P)`` at the newest IMU sample; call only when :meth:`ready`."""
        c, n = self.config, self.noise
        t = self._t[-1]
        w = np.array(self._imu)
        gyro, accel = w[:, :3].mean(axis=0), w[:, 3:].mean(axis=0)
        q = up_to_world(accel)
        dt = (self._t[-1] - self._t[0]) / (len(self._t) - 1)
        sigma_heading = math.pi
        h = np.zeros(2)  # heading error per tilt error
        if self._mag:
            fields = np.array([m / np.linalg.norm(m) for _, m in self._mag])
            m = quat.rotate(q, fields.mean(axis=0))
            heading = 0.5 * math.pi - self.declination - math.atan2(m[1], m[0])
            q = quat.multiply(quat.exp([0.0, 0.0, heading]), q)
            # The mean's heading residual r = δψ + H_tilt δθ_tilt + noise is zero by
            # construction (see .fusion.mag), so δψ = -H_tilt δθ_tilt - noise.
            m = quat.rotate(quat.exp([0.0, 0.0, heading]), m)
            h2 = m[0] * m[0] + m[1] * m[1]
            h = m[2] * m[:2] / h2
            sigma_heading = n.mag_sigma / math.sqrt(h2 * len(fields))
        # The tilt error is not correlated with the accelerometer bias here: hovering, the
        # mean specific force also holds the vehicle's own small accelerations, which a
        # bias-only model would turn into a wrong bias.
        sigma_tilt = math.hypot(c.sigma_accel_bias, n.accel_noise / math.sqrt(dt * len(w))) / GRAVITY
        J = np.eye(3)
        J[2, :2] = h
        P_th = J @ np.diag([sigma_tilt ** 2, sigma_tilt ** 2, sigma_heading ** 2]) @ J.T
        q = quat.normalize(q)
        p = np.asarray(self._fix.position, dtype=float) - quat.rotate(q, self.lever_arm)
        x = tuple(np.concatenate([p, np.zeros(3), q, gyro, np.zeros(3)]).tolist())
        P = np.zeros((N_ERR, N_ERR))
        P[P_, P_] = np.diag(gnss.sigma(self._fix, self.noise) ** 2)
        P[TH, TH] = P_th
        P[V, V] = c.sigma_velocity ** 2 * np.eye(3)
        # The bias is the window's mean rate: its prior widens by the mean's own standard
        # error, which dominates for a noisy gyro (0.05 rad/s at 1 rad/s per sample).
        P[BG, BG] = (c.sigma_gyro_bias ** 2 + n.gyro_noise ** 2 / (dt * len(w))) * np.eye(3)
        P[BA, BA] = c.sigma_accel_bias ** 2 * np.eye(3)
        return t, x, P
