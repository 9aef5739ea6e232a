"""Named noise presets: the thesis' Kalman coefficient tables and our physical default.

The thesis' filter (agilicious ``ekf_imu``, thesis Table 6) predicts
``P = F P Fᵀ + G R_IMU Gᵀ + Q`` once per IMU sample (3 ms, thesis Table 9) over a
quaternion state and updates with a 7-D pose ``[p, q]``. Its coefficients are variances;
they map onto this filter's densities as follows (``dt = 0.003 s``):

- ``R_pos`` (m², fixed position variance) -> ``gnss_sigma_floor = √R_pos`` with
  ``gnss_sigma_scale = 0``: the thesis ignored the receiver's reported accuracy.
- ``R_att`` (variance of each quaternion component; the vector part is ≈ θ/2) ->
  ``attitude_sigma = 2 √R_att`` (clipped to 1 rad), no inflation. The thesis' attitude measurement held
  magnetometer yaw with the same variance: a heading σ of ``2 √R_att`` is a unit-field σ
  of ``√R_att`` at a 60° inclination (horizontal share 0.5) -> ``mag_sigma = √R_att``.
- ``R_acc``, ``R_omega`` (per-sample variances of the IMU, entering through ``dt G``) ->
  ``accel_noise = √(R_acc dt)``, ``gyro_noise = √(R_omega dt)``: the same variance per second.
- ``Q_pos``, ``Q_vel`` (per-step additive variances) -> ``position_walk = √(Q_pos / dt)``,
  ``velocity_walk = √(Q_vel / dt)``; ``Q_att`` (per step, quaternion components) ->
  ``attitude_walk = √(4 Q_att / dt)``; ``Q_bome``, ``Q_bacc`` -> bias random walks
  ``√(Q / dt)``.

That the thesis' Q was added per step (not scaled by dt) is read from its Table 6; the
mapping keeps each coefficient's effect per second of flight. Several of its values
(Q_vel = 1e3, Q_att = 10) make prediction almost meaningless — they are reproduced, not
endorsed.

``default`` is derived from the sensor specification (thesis Tables 8-9): gyro 1°/s white
per 400 Hz sample (0.0175 · √0.0025 = 8.7e-4 rad/s/√Hz), accelerometer 0.1 m/s² per sample
(5e-3 m/s²/√Hz), RTK σ from the receiver (1 cm) with a 5 mm floor, FC attitude 0.5° widened
1.5x for its correlation with our own gyro (and fused at most every 40 ms by the facade:
the information of ≈ 11 independent samples per second), magnetometer 0.05 of the unit
field, the bias random walks of the IMU specification (1e-4 rad/s/√s, 1e-3 m/s²/√s) and no
artificial process noise.
"""
from __future__ import annotations

import math

from .ekf import NoiseParams

THESIS_DT = 0.003
"""IMU sample time of the thesis' filter (s), Table 9."""

THESIS_TABLES: dict[str, dict[str, float]] = {
    "thesis_table7": dict(R_pos=1e-5, R_att=1e-5, R_acc=1e2, R_omega=1e-4, Q_pos=1e-5, Q_att=1e1,
                          Q_vel=1e1, Q_bome=1e-1, Q_bacc=1e-1),
    "thesis_table10": dict(R_pos=1e-5, R_att=7.6e-5, R_acc=1e2, R_omega=1e-5, Q_pos=1e-5, Q_att=1e-1,
                           Q_vel=1e2, Q_bome=3e-4, Q_bacc=1e-1),
    "thesis_table12": dict(R_pos=1e-5, R_att=7.6e-5, R_acc=1e2, R_omega=1e-5, Q_pos=1e-5, Q_att=1e-1,
                           Q_vel=1e3, Q_bome=3e-4, Q_bacc=1e-1),
    "thesis_table18": dict(R_pos=1e-3, R_att=7.6e-1, R_acc=1e-1, R_omega=1e-5, Q_pos=1e-5, Q_att=0.0,
                           Q_vel=1e-5, Q_bome=3e-4, Q_bacc=1e-1),
    "thesis_table29": dict(R_pos=1e-1, R_att=7.6e-1, R_acc=1e-1, R_omega=1e-5, Q_pos=1e-5, Q_att=0.0,
                           Q_vel=1e-5, Q_bome=3e-4, Q_bacc=1e-1),
    "thesis_table31": dict(R_pos=1e-3, R_att=7.6e-1, R_acc=1e1, R_omega=1e-3, Q_pos=1e-5, Q_att=0.0,
                           Q_vel=1e-5, Q_bome=3e-4, Q_bacc=1e-1),
}
"""The thesis' coefficients verbatim (Tables 7, 10, 12, 18, 29, 31)."""


def from_thesis(c: dict[str, float], dt: float = THESIS_DT) -> NoiseParams:
    """Noise parameters equivalent to one thesis coefficient table (see module docstring)."""
    return NoiseParams(
        gyro_noise=math.sqrt(c["R_omega"] * dt),
        accel_noise=math.sqrt(c["R_acc"] * dt),
        gyro_bias_walk=math.sqrt(c["Q_bome"] / dt),
        accel_bias_walk=math.sqrt(c["Q_bacc"] / dt),
        position_walk=math.sqrt(c["Q_pos"] / dt),
        attitude_walk=math.sqrt(4.0 * c["Q_att"] / dt),
        velocity_walk=math.sqrt(c["Q_vel"] / dt),
        gnss_sigma_scale=0.0,
        gnss_sigma_floor=math.sqrt(c["R_pos"]),
        attitude_sigma=min(2.0 * math.sqrt(c["R_att"]), 1.0),
        attitude_inflation=1.0,
        mag_sigma=min(math.sqrt(c["R_att"]), 1.0),
    )


PRESETS: dict[str, NoiseParams] = {
    "default": NoiseParams(),
    **{name: from_thesis(c) for name, c in THESIS_TABLES.items()},
}


def preset(name: str) -> NoiseParams:
    """The named preset; ValueError naming the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown estimator preset {name!r}; known: {', '.join(PRESETS)}") from None
