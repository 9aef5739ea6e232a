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


# Reference fields interpolated linearly (yaw separately, as an angle).
_FIELDS = ("p", "v", "a", "j", "s", "q", "omega", "omega_dot", "thrust")


class ReferenceSampler:
    """Samples ``trajectory`` on the MPC's node grid.

    ``horizon``: number of intervals N; ``dt``: interval length (s); ``rotor_drag``:
    ``(dx, dy, dz)`` (1/s) of the model the reference must be feasible for, None for none;
    ``resolution``: spacing (s) of the table the window is interpolated from.

    Why a table: evaluating the trajectory and the flatness map for a window costs about
    0.8 ms per tick, a third of the controller's budget, for values that do not change
    between ticks. The table is built once (vectorised, a few ms for a 20 s lap) and a
    window is a linear interpolation in it; at 5 ms spacing that is off by ``a h²/8`` ≈
    0.1 mm in position at 38 m/s², far below what the controller can track.
    """

    def __init__(
        self,
        trajectory: Trajectory,
        horizon: int,
        dt: float,
        rotor_drag: tuple[float, float, float] | None = None,
        resolution: float = 0.005,
    ):
        if horizon < 1 or dt <= 0.0 or resolution <= 0.0:
            raise ValueError(f"horizon must be >= 1 and dt, resolution > 0, got {horizon}, {dt}, {resolution}")
        self.trajectory = trajectory
        self.horizon = int(horizon)
        self.dt = float(dt)
        self.offsets = np.arange(self.horizon + 1) * self.dt
        self._step = float(resolution)
        drag = (0.0, 0.0, 0.0) if rotor_drag is None else rotor_drag
        rows = max(2, int(np.ceil(trajectory.duration / self._step)) + 1)
        table = self._exact(np.arange(rows) * self._step, drag)
        # All interpolated fields side by side, so that a window is one gather and one lerp.
        columns, self._slices, start = [], {}, 0
        for f in _FIELDS:
            col = getattr(table, f).reshape(rows, -1)
            columns.append(col)
            self._slices[f] = slice(start, start + col.shape[1])
            start += col.shape[1]
        self._table = np.hstack(columns)
        self._yaw = table.yaw

    def _exact(self, times: np.ndarray, drag: tuple[float, float, float]) -> Reference:
        """Drag-aware reference at ``times`` (clipped to the trajectory), quaternions made
        sign-continuous along it."""
        flat = self.trajectory.flat(np.clip(times, 0.0, self.trajectory.duration))
        k = 0.5 * (drag[0] + drag[1])
        shifted = FlatOutputs(**{**{f: getattr(flat, f) for f in flat.__dataclass_fields__},
                                 "a": flat.a + k * flat.v, "j": flat.j + k * flat.a, "s": flat.s + k * flat.j})
        ref = reference_from_flat(shifted, gravity=self.trajectory.gravity)
        z_b = quat.rotate(ref.q, np.array([0.0, 0.0, 1.0]))
        thrust = ref.thrust + (drag[2] - k) * np.einsum("ij,ij->i", z_b, flat.v)
        q = ref.q
        same_side = np.einsum("ij,ij->i", q[1:], q[:-1]) >= 0.0
        sign = np.concatenate([[1.0], np.cumprod(np.where(same_side, 1.0, -1.0))])
        return Reference(**{
            **{f: getattr(ref, f) for f in ref.__dataclass_fields__},
            "t": times, "a": flat.a, "j": flat.j, "s": flat.s, "q": q * sign[:, None], "thrust": thrust,
        })

    def window(self, t: float) -> Reference:
        """Reference at ``t + k dt``, k = 0..N: every field has N + 1 rows; ``a, j, s`` are
        the trajectory's own, attitude, rates and thrust include the drag feed-forward.

        The quaternions are sign-continuous along the window (each row in the same
        hemisphere as the previous one), so an error ``q_ref* ⊗ q`` taken node by node does
        not jump when the trajectory's own sign convention flips mid-window.
        """
        times = t + self.offsets
        pos = np.clip(times, 0.0, self.trajectory.duration) / self._step
        i = np.minimum(pos.astype(int), len(self._table) - 2)
        frac = pos - i
        rows = self._table[i] + frac[:, None] * (self._table[i + 1] - self._table[i])
        fields = {f: rows[:, sl] for f, sl in self._slices.items()}
        fields["thrust"] = fields["thrust"][:, 0]
        fields["q"] = fields["q"] / np.linalg.norm(fields["q"], axis=1, keepdims=True)
        # Yaw is an angle: interpolate the wrapped difference.
        yaw = quat.wrap_angle(self._yaw[i] + frac * quat.wrap_angle(self._yaw[i + 1] - self._yaw[i]))
        return Reference(t=times, yaw=yaw, **fields)
