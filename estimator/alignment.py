"""Initial alignment from the first seconds of data, the vehicle standing still.

Tilt from the averaged accelerometer (at rest it measures +g along world up), gyro bias
from the averaged gyro, heading from the magnetometer tilt-compensated with that tilt,
position from the latest fix (minus the lever arm). Built as quaternions — a shortest-arc
rotation onto the measured "up", then a rotation about world z — so alignment works in any
resting attitude, upside down included. Motion during the window restarts it.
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
    """Alignment window, rest detection and the initial 1-σ uncertainties."""

    window_s: float = field(default=0.5, metadata={"range": (0.01, 60.0)})
    rest_gyro_rad_s: float = field(default=0.2, metadata={"range": (0.01, 10.0)})
    rest_accel_m_s2: float = field(default=1.5, metadata={"range": (0.01, 50.0)})
    sigma_velocity: float = field(default=0.1, metadata={"range": (1e-4, 100.0)})
    sigma_tilt_rad: float = field(default=math.radians(2.0), metadata={"range": (1e-5, 3.2)})
    sigma_yaw_rad: float = field(default=math.radians(10.0), metadata={"range": (1e-5, 3.2)})
    sigma_gyro_bias: float = field(default=math.radians(0.5), metadata={"range": (1e-6, 1.0)})
    sigma_accel_bias: float = field(default=0.2, metadata={"range": (1e-5, 10.0)})


def up_to_world(up_body: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternion rotating the body vector ``up_body`` onto world +z."""
    u = up_body / np.linalg.norm(up_body)
    axis = np.cross(u, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), u[2]
    if s < 1e-9:  # already up, or exactly upside down: any horizontal axis will do
        return quat.IDENTITY.copy() if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    return quat.exp(axis / s * math.atan2(s, c))


class Aligner:
    """Collects rest data until IMU window, a fix and (if required) a mag sample exist."""

    def __init__(self, config: AlignmentConfig, noise: NoiseParams, lever_arm: np.ndarray,
                 calibration: MagCalibration, declination: float, require_mag: bool):
        self.config, self.noise = config, noise
        self.lever_arm, self.calibration = lever_arm, calibration
        self.declination, self.require_mag = declination, require_mag
        self._imu: list[tuple] = []
        self._fix: GnssFix | None = None
        self._mag: list[np.ndarray] = []

    def add_imu(self, t: float, gyro: np.ndarray, accel: np.ndarray) -> None:
        at_rest = (np.linalg.norm(gyro) < self.config.rest_gyro_rad_s
                   and abs(np.linalg.norm(accel) - GRAVITY) < self.config.rest_accel_m_s2)
        if not at_rest:
            self._imu.clear()
            self._mag.clear()
            return
        self._imu.append((t, gyro, accel))
        while self._imu[-1][0] - self._imu[0][0] > self.config.window_s:
            self._imu.pop(0)

    def add_fix(self, fix: GnssFix) -> None:
        if gnss.sigma(fix, self.noise) is not None:
            self._fix = fix

    def add_mag(self, field_raw: np.ndarray) -> None:
        self._mag.append(self.calibration.apply(field_raw))

    def ready(self) -> bool:
        return (len(self._imu) > 1 and self._imu[-1][0] - self._imu[0][0] >= 0.99 * self.config.window_s
                and self._fix is not None and (bool(self._mag) or not self.require_mag))

    def solve(self) -> tuple[float, State, np.ndarray]:
        """``(t, x, P)`` at the newest IMU sample; call only when :meth:`ready`."""
        c = self.config
        t = self._imu[-1][0]
        gyro = np.mean([s[1] for s in self._imu], axis=0)
        accel = np.mean([s[2] for s in self._imu], axis=0)
        q = up_to_world(accel)
        sigma_yaw = math.pi
        if self._mag:
            m = quat.rotate(q, np.mean(self._mag, axis=0))
            heading = 0.5 * math.pi - self.declination - math.atan2(m[1], m[0])
            q = quat.multiply(quat.exp([0.0, 0.0, heading]), q)
            sigma_yaw = c.sigma_yaw_rad
        q = quat.normalize(q)
        p = np.asarray(self._fix.position, dtype=float) - quat.rotate(q, self.lever_arm)
        x = tuple(np.concatenate([p, np.zeros(3), q, gyro, np.zeros(3)]).tolist())
        P = np.zeros((N_ERR, N_ERR))
        P[P_, P_] = np.diag(gnss.sigma(self._fix, self.noise) ** 2)
        P[TH, TH] = np.diag([c.sigma_tilt_rad ** 2, c.sigma_tilt_rad ** 2, sigma_yaw ** 2])
        P[V, V] = c.sigma_velocity ** 2 * np.eye(3)
        P[BG, BG] = c.sigma_gyro_bias ** 2 * np.eye(3)
        P[BA, BA] = c.sigma_accel_bias ** 2 * np.eye(3)
        return t, x, P
