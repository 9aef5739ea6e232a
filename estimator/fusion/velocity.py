"""GNSS horizontal velocity fusion (the receiver's speed and course over ground).

Course over ground is not heading for a quadrotor (it can fly sideways), so it is never
fused as yaw; the velocity vector it builds is fused instead, and heading follows from the
velocity/attitude coupling of the dynamics whenever the vehicle accelerates. Below
``min_speed`` the receiver's course is noise (and many receivers freeze it), so the
measurement is unused.

Model: ``z = (v + R (ω x l))[e, n] + n``; the lever-arm term is the antenna's rotational
velocity. Jacobians: ``δv``: I, ``δθ``: ``-[R (ω x l)]x``, ``δb_g``: ``R [l]x`` (ω = ω_m - b_g).
"""
from __future__ import annotations

import numpy as np

from ..ekf import N_ERR, Innovation, Nominal, NoiseParams, cross_matrix
from ..measurements import GnssFix


def innovation(nom: Nominal, dt: float, fix: GnssFix, lever_arm: np.ndarray,
               noise: NoiseParams, min_speed: float) -> Innovation | None:
    """Horizontal velocity innovation (2,), or None without a usable velocity."""
    if fix.velocity is None:
        return None
    measured = np.asarray(fix.velocity, dtype=float)
    if not np.all(np.isfinite(measured)) or np.hypot(*measured) < min_speed:
        return None
    R = nom.rotation_at(dt)
    arm_vel_w = R @ np.cross(nom.omega, lever_arm)
    H = np.zeros((2, N_ERR))
    H[:, 6:8] = np.eye(2)
    H[:, 3:6] = -cross_matrix(arm_vel_w)[:2]
    H[:, 9:12] = (R @ cross_matrix(lever_arm))[:2]
    s = max(fix.velocity_sigma or 0.0, noise.gnss_velocity_sigma)
    residual = measured - (nom.v[:2] + arm_vel_w[:2])
    return Innovation(residual, H, s * s * np.eye(2))
