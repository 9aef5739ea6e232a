"""RTK position fusion with the antenna lever arm.

Model: ``z = p(t) + R(t) l + n``, ``l`` the antenna position in body FLU (m). With the
world-frame attitude error ``R_true l = R l - [R l]x δθ``, and ``t = t_node + dt``:
``H = [I, -[R l]x, dt I, R [l]x dt, 0]`` (the gyro-bias term: the attitude is carried
over dt with the bias-corrected rate).

Noise: the receiver's 1-σ (GST) scaled by ``gnss_sigma_scale``, but never below a floor that
depends on the fix quality — a receiver that claims 1 cm in RTK-float is not believed.
``gnss_sigma_scale = 0`` ignores the receiver and uses the floor alone (the thesis' fixed
R_pos).
"""
from __future__ import annotations

import numpy as np

from ..ekf import N_ERR, Innovation, Nominal, NoiseParams, cross_matrix
from ..measurements import FixQuality, GnssFix

QUALITY_FLOOR_M = {
    FixQuality.RTK_FIXED: 0.0,  # the configured floor alone
    FixQuality.RTK_FLOAT: 0.2,
    FixQuality.DGPS: 0.5,
    FixQuality.PPS: 0.5,
    FixQuality.SINGLE: 1.5,
    FixQuality.DEAD_RECKONING: 10.0,
}
"""Smallest 1-σ (m) believed for each fix quality, typical of u-blox-class receivers."""


_H_TEMPLATE = np.zeros((3, N_ERR))
_H_TEMPLATE[:, 0:3] = _H_TEMPLATE[:, 6:9] = np.eye(3)
_H_TEMPLATE.flags.writeable = False


def sigma(fix: GnssFix, noise: NoiseParams) -> np.ndarray | None:
    """Per-axis 1-σ (3,) used for a fix, or None for an invalid fix."""
    floor_q = QUALITY_FLOOR_M.get(fix.fix_quality)
    if floor_q is None:
        return None
    reported = np.asarray(fix.sigma, dtype=float)
    if not np.all(np.isfinite(reported)):
        reported = np.zeros(3)
    return np.maximum(noise.gnss_sigma_scale * reported, max(floor_q, noise.gnss_sigma_floor))


def innovation(nom: Nominal, dt: float, fix: GnssFix, lever_arm: np.ndarray,
               noise: NoiseParams) -> Innovation | None:
    """Position innovation of ``fix`` against the state ``dt`` s before its validity."""
    s = sigma(fix, noise)
    if s is None or not np.all(np.isfinite(fix.position)):
        return None
    R = nom.rotation_at(dt)
    arm_w = R @ lever_arm
    H = _H_TEMPLATE.copy()
    H[:, 3:6] = -cross_matrix(arm_w)
    H[:, 6:9] *= dt
    H[:, 9:12] = (dt * R) @ cross_matrix(lever_arm)
    residual = np.asarray(fix.position, dtype=float) - (nom.position_at(dt) + arm_w)
    return Innovation(residual, H, np.diag(s * s))
