"""FC roll/pitch fused as the direction of gravity.

Only the FC's tilt is used: ``m = R_fcᵀ e_z``, the world "up" seen in the body. Mapped back
to world with our attitude, ``R m = Exp(-δθ) e_z ≈ e_z + e_z x δθ = e_z + (-δθ_y, δθ_x, 0)``,
so the residual is the horizontal part of ``R m`` (2,) with ``H_δθ = [[0, -1, 0], [1, 0, 0]]``:
no Euler angles (valid at ±90° pitch and upside down), and a zero world-z column, so the
measurement carries no heading information. The heading error is also frozen in the gain,
so correlations cannot leak the FC's tilt into our yaw.

The FC estimate is computed from the same gyro as our prediction, so its errors are
correlated with ours in time; the facade decimates it and ``attitude_inflation`` widens R.
"""
from __future__ import annotations

import numpy as np

from ..ekf import N_ERR, YAW, Innovation, Nominal, NoiseParams
from ..measurements import AttitudeSample
from ..quaternion import to_matrix

_H_TILT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def innovation(nom: Nominal, dt: float, sample: AttitudeSample, noise: NoiseParams) -> Innovation | None:
    """Tilt innovation (2,) of an FC attitude sample."""
    q = np.asarray(sample.q, dtype=float)
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 0.5:
        return None
    up_body = to_matrix(q / np.linalg.norm(q))[2]  # R_fcᵀ e_z is the third row of R_fc
    residual = (nom.rotation_at(dt) @ up_body)[:2]
    H = np.zeros((2, N_ERR))
    H[:, 3:6] = _H_TILT
    s = (sample.sigma_rad or noise.attitude_sigma) * noise.attitude_inflation
    return Innovation(residual, H, s * s * np.eye(2), frozen=(YAW,))
