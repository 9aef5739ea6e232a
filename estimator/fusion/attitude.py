"""FC roll/pitch fused as the direction of gravity.

Only the FC's tilt is used: ``m = R_fcᵀ e_z``, the world "up" seen in the body. Mapped back
to world with our attitude, ``R m = Exp(-δθ) e_z ≈ e_z + e_z x δθ = e_z + (-δθ_y, δθ_x, 0)``,
so the residual is the horizontal part of ``u = R m`` (2,). Exactly, ``H_δθ`` is the top two
rows of ``[u]x``, ``[[0, -1, 0], [1, 0, 0]]`` at zero residual: no Euler angles (valid at
±90° pitch and upside down), and a world-z column only of the size of the residual itself,
so the measurement carries no heading information. The heading error is also frozen in
the gain, so correlations cannot leak the FC's tilt into our yaw.

The FC estimate is computed from the same gyro as our prediction, so its errors are
correlated with ours in time; the facade decimates it and ``attitude_inflation`` widens R.
"""
from __future__ import annotations

import numpy as np

from ..ekf import N_ERR, YAW, Innovation, Nominal, NoiseParams
from ..measurements import AttitudeSample



def innovation(nom: Nominal, dt: float, sample: AttitudeSample, noise: NoiseParams) -> Innovation | None:
    """Tilt innovation (2,) of an FC attitude sample."""
    w, x, y, z = np.asarray(sample.q, dtype=float).tolist()
    n2 = w * w + x * x + y * y + z * z
    if not 0.25 < n2 < 4.0:  # also false for NaN
        return None
    # R_fcᵀ e_z, the third row of R_fc, for a quaternion of squared norm n2.
    up_body = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]) / n2
    ux, uy, uz = (nom.rotation_at(dt) @ up_body).tolist()
    H = np.zeros((2, N_ERR))
    H[0, 4], H[0, 5], H[1, 3], H[1, 5] = -uz, uy, uz, -ux
    s = (sample.sigma_rad or noise.attitude_sigma) * noise.attitude_inflation
    return Innovation(np.array([ux, uy]), H, s * s * np.eye(2), frozen=(YAW,))
