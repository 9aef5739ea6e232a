"""Summary statistics of a trajectory, as in thesis Tables 14-15."""
from __future__ import annotations

import numpy as np

from .trajectory import Trajectory


def trajectory_statistics(traj: Trajectory, dt: float = 0.001) -> dict[str, float]:
    """Statistics over ``[0, duration]`` sampled every ``dt`` seconds.

    Keys: ``avg_velocity_mps`` (mean |v|), ``max_velocity_mps`` (max |v|),
    ``max_acceleration_mps2`` (max |a|, linear acceleration without gravity),
    ``max_rate_dps`` (max |ω| of the flatness body rates, °/s), ``duration_s``.
    """
    ref = traj.sample(traj.times(dt))
    speed = np.linalg.norm(ref.v, axis=-1)
    return {
        "avg_velocity_mps": float(speed.mean()),
        "max_velocity_mps": float(speed.max()),
        "max_acceleration_mps2": float(np.linalg.norm(ref.a, axis=-1).max()),
        "max_rate_dps": float(np.degrees(np.linalg.norm(ref.omega, axis=-1).max())),
        "duration_s": float(traj.duration),
    }
