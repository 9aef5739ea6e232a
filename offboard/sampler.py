"""Reference windows for a receding-horizon controller.

The MPC needs, at every control tick, the reference state and inputs at its ``horizon + 1``
shooting nodes ``t, t + dt, ..., t + horizon dt``. The trajectory already holds its first
sample before 0 (start from hover) and its last after ``duration`` (end in hover), so a
window reaching past either end is simply held there.

Rotor drag in the feed-forward: with drag ``a_drag = −R diag(d) Rᵀ v`` and equal x/y
coefficients ``dx = dy``, ``R diag(d) Rᵀ v = dx v + (dz − dx) z_b (z_b·v)``, so

    a + g e_z + dx v = (c − (dz − dx) z_b·v) z_b

and the model stays differentially flat (Faessler et al. 2018): the plain flatness map
applied to the shifted acceleration ``a + dx v`` (jerk ``j + dx a``, snap ``s + dx j``) gives
the exact attitude, rates and angular accelerations, and the thrust gains
``(dz − dx) z_b·v``. Without this the feed-forward ignores drag and the MPC trades tracking
error against deviating from it. Unequal dx, dy use their mean (approximate).
"""
from __future__ import annotations

import numpy as np

from estimator import quaternion as quat

from .flatness import reference_from_flat
from .trajectory import FlatOutputs, Reference, Trajectory


class ReferenceSampler:
    """Samples ``trajectory`` on the MPC's node grid.

    ``horizon``: number of intervals N; ``dt``: interval length (s); ``rotor_drag``:
    ``(dx, dy, dz)`` (1/s) of the model the reference must be feasible for, None for none.
    """

    def __init__(
        self, trajectory: Trajectory, horizon: int, dt: float, rotor_drag: tuple[float, float, float] | None = None
    ):
        if horizon < 1 or dt <= 0.0:
            raise ValueError(f"horizon must be >= 1 and dt > 0, got {horizon}, {dt}")
        self.trajectory = trajectory
        self.horizon = int(horizon)
        self.dt = float(dt)
        self.offsets = np.arange(self.horizon + 1) * self.dt
        drag = (0.0, 0.0, 0.0) if rotor_drag is None else rotor_drag
        self._d_xy = 0.5 * (drag[0] + drag[1])
        self._d_z = drag[2]

    def window(self, t: float) -> Reference:
        """Reference at ``t + k dt``, k = 0..N: every field has N + 1 rows; ``a, j, s`` are
        the trajectory's own, attitude, rates and thrust include the drag feed-forward.

        The quaternions are made sign-continuous along the window (each row in the same
        hemisphere as the previous one), so an error ``q_ref* ⊗ q`` taken node by node does
        not jump when the trajectory's own sign convention flips mid-window.
        """
        times = t + self.offsets
        flat = self.trajectory.flat(np.clip(times, 0.0, self.trajectory.duration))
        k = self._d_xy
        shifted = FlatOutputs(**{**{f: getattr(flat, f) for f in flat.__dataclass_fields__},
                                 "a": flat.a + k * flat.v, "j": flat.j + k * flat.a, "s": flat.s + k * flat.j})
        ref = reference_from_flat(shifted, gravity=self.trajectory.gravity)
        z_b = quat.rotate(ref.q, np.array([0.0, 0.0, 1.0]))
        thrust = ref.thrust + (self._d_z - k) * np.einsum("ij,ij->i", z_b, flat.v)
        q = ref.q
        same_side = np.einsum("ij,ij->i", q[1:], q[:-1]) >= 0.0
        sign = np.concatenate([[1.0], np.cumprod(np.where(same_side, 1.0, -1.0))])
        return Reference(**{
            **{f: getattr(ref, f) for f in ref.__dataclass_fields__},
            "t": times, "a": flat.a, "j": flat.j, "s": flat.s, "q": q * sign[:, None], "thrust": thrust,
        })
