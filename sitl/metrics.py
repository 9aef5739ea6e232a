"""Error metrics of the thesis (Eq. 9) and their 3-D companions.

Per-axis RMSE of position (x, y, z) and per Euler angle (roll, pitch, yaw); the thesis
"total" is the RMS over the three components together, i.e. sqrt(mean(e_x² + e_y² + e_z²) / 3),
which is what Tables 11-31 report. ``position3d`` is the RMS of the error norm and
``attitude_geodesic`` the RMS of the rotation angle between the two attitudes.

The Euler errors are the ZYX angles of the world-frame error rotation ``q_a ⊗ q_b*``,
not differences of Euler angles: near ±90° pitch (the race track passes 89°) Euler
differences blow up for tiny rotations, while the error rotation stays well-defined and
equals the plain angle differences in level flight.
"""
from __future__ import annotations

import numpy as np

from estimator import quaternion as quat


def _rms(x: np.ndarray, axis=None) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=axis))


def position_errors(p_a: np.ndarray, p_b: np.ndarray, prefix: str) -> dict[str, float]:
    """Position RMSE keys ``{prefix}_{x,y,z,position,position3d}_rmse_m`` for (N, 3) arrays."""
    e = np.asarray(p_a, dtype=float) - np.asarray(p_b, dtype=float)
    axes = _rms(e, axis=0)
    return {
        f"{prefix}_x_rmse_m": float(axes[0]),
        f"{prefix}_y_rmse_m": float(axes[1]),
        f"{prefix}_z_rmse_m": float(axes[2]),
        f"{prefix}_position_rmse_m": float(_rms(e)),
        f"{prefix}_position3d_rmse_m": float(_rms(np.linalg.norm(e, axis=1))),
    }


def attitude_errors(q_a: np.ndarray, q_b: np.ndarray, prefix: str) -> dict[str, float]:
    """Attitude RMSE keys ``{prefix}_{roll,pitch,yaw,attitude,attitude_geodesic}_rmse_deg``
    for (N, 4) quaternion arrays."""
    q_err = quat.normalize(quat.multiply(q_a, quat.conjugate(q_b)))
    e = np.degrees(quat.wrap_angle(quat.to_euler(q_err)))
    axes = _rms(e, axis=0)
    return {
        f"{prefix}_roll_rmse_deg": float(axes[0]),
        f"{prefix}_pitch_rmse_deg": float(axes[1]),
        f"{prefix}_yaw_rmse_deg": float(axes[2]),
        f"{prefix}_attitude_rmse_deg": float(_rms(e)),
        f"{prefix}_attitude_geodesic_rmse_deg": float(_rms(np.degrees(quat.angle_between(q_a, q_b)))),
    }


def pose_errors(p_a, q_a, p_b, q_b, prefix: str) -> dict[str, float]:
    """Position and attitude RMSE keys together (see the two functions above)."""
    return {**position_errors(p_a, p_b, prefix), **attitude_errors(q_a, q_b, prefix)}
