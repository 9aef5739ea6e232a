"""Trajectories as CSV files in the rpg/agilicious column format.

Columns (any subset containing ``t, p_x, p_y, p_z``, in any order, read by header name):
``t, p_{x,y,z}, q_{w,x,y,z}, v_*, w_*, a_lin_*, a_rot_*, u_1..u_4, jerk_*, snap_*`` — world
ENU, q body -> world (Hamilton, w first), w body rates (rad/s), u rotor thrusts (N).

Import keeps only what defines the trajectory: p, v, a (v and a derived by a local cubic
fit when absent) and the yaw of q. Attitude, rates and thrust are then re-derived by
flatness, so they are consistent with p/v/a by construction; the file's ``w_*``, ``a_rot``,
``u`` and jerk/snap columns are not trusted (in real planner output the rates disagree
with the quaternion sequence). p is the quintic Hermite interpolant of (p, v, a) between
knots, so a is continuous and jerk and snap follow analytically.

Files are printed with few digits (5 significant in real planner output: 1 mm at 10 m),
and an exact Hermite fit through such samples turns the rounding into jerk of order
δp/h³ (10⁴ m/s³ at h = 10 ms). So knot positions are the exact integral of the (v, a)
Hermite velocity, pulled back to the file's p by a slowly varying (0.5 s) correction, and
knots are at least ``knot_spacing_s`` apart.

Yaw is the tilt-twist yaw of the file's q (``flatness.twist_yaw``), unwrapped, with
glitches removed by a Hampel filter (a sample further than ``glitch_threshold`` from the
median of its neighbourhood is replaced by interpolation), then interpolated the same way
with rate and acceleration from a local cubic least-squares fit. Without q columns yaw is 0.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .flatness import twist_yaw
from .model import VehicleParams, allocation_matrix
from .polynomial import N_COEFF, PiecewisePolynomial
from .trajectory import FlatOutputs, Trajectory

COLUMNS = (
    "t,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v_x,v_y,v_z,w_x,w_y,w_z,a_lin_x,a_lin_y,a_lin_z,"
    "a_rot_x,a_rot_y,a_rot_z,u_1,u_2,u_3,u_4,jerk_x,jerk_y,jerk_z,snap_x,snap_y,snap_z"
).split(",")
_XYZ = ("x", "y", "z")


def quintic_hermite(t: np.ndarray, y: np.ndarray, dy: np.ndarray, ddy: np.ndarray) -> PiecewisePolynomial:
    """Piecewise quintic through samples at times ``t`` (N,) matching value, first and second
    derivative ``y, dy, ddy`` (N, D) at both ends of every interval."""
    h = np.diff(t)[:, None]
    p0, p1 = y[:-1], y[1:]
    v0, v1 = dy[:-1] * h, dy[1:] * h
    a0, a1 = ddy[:-1] * h**2, ddy[1:] * h**2
    dp = p1 - p0
    c = np.zeros((len(h), N_COEFF, y.shape[1]))
    c[:, 0], c[:, 1], c[:, 2] = p0, v0, 0.5 * a0
    c[:, 3] = 10.0 * dp - 6.0 * v0 - 4.0 * v1 - 1.5 * a0 + 0.5 * a1
    c[:, 4] = -15.0 * dp + 8.0 * v0 + 7.0 * v1 + 1.5 * a0 - a1
    c[:, 5] = 6.0 * dp - 3.0 * (v0 + v1) - 0.5 * (a0 - a1)
    return PiecewisePolynomial(c, np.diff(t))


def _windows(n: int, half: int) -> np.ndarray:
    """Index windows of 2·half+1 samples around each sample, shifted inside [0, n), (n, W)."""
    w = min(2 * half + 1, n)
    start = np.clip(np.arange(n) - half, 0, n - w)
    return start[:, None] + np.arange(w)


def local_derivatives(t: np.ndarray, y: np.ndarray, half: int, order: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed value, first and second derivative of ``y`` (N, D) sampled at ``t`` (N,), from a
    least-squares polynomial of ``order`` over ``half`` samples either side (Savitzky–Golay
    for non-uniform times). Returns three (N, D) arrays."""
    idx = _windows(len(t), half)
    scale = np.median(np.diff(t))
    x = (t[idx] - t[:, None]) / scale  # (N, W), O(1) for conditioning
    V = x[..., None] ** np.arange(order + 1)  # (N, W, K)
    coef = np.linalg.solve(np.einsum("nwk,nwl->nkl", V, V), np.einsum("nwk,nwd->nkd", V, y[idx]))
    return coef[:, 0], coef[:, 1] / scale, 2.0 * coef[:, 2] / scale**2


def remove_glitches(y: np.ndarray, half: int, threshold: float) -> np.ndarray:
    """Hampel filter on (N,): samples further than ``threshold`` from their window median are
    replaced by linear interpolation over the remaining ones. A monotonic stretch passes
    untouched (its window median is the centre sample), so fast but genuine yaw survives."""
    med = np.median(y[_windows(len(y), half)], axis=1)
    good = np.abs(y - med) <= threshold
    i = np.arange(len(y))
    return np.interp(i, i[good], y[good])


class SampledTrajectory(Trajectory):
    """A trajectory through samples (``t`` (N,) increasing from 0, p/v/a (N, 3) world ENU,
    yaw with rate and acceleration (N,)), interpolated by quintic Hermite pieces."""

    def __init__(self, t, p, v, a, yaw, yaw_rate, yaw_acc, name: str = "csv"):
        t = np.asarray(t, dtype=float)
        self.position = quintic_hermite(t, np.asarray(p, float), np.asarray(v, float), np.asarray(a, float))
        self.yaw = quintic_hermite(t, *(np.asarray(x, float)[:, None] for x in (yaw, yaw_rate, yaw_acc)))
        self.name = name

    @property
    def duration(self) -> float:
        return float(self.position.knots[-1])

    def flat(self, t: np.ndarray) -> FlatOutputs:
        d = self.position.derivatives(t, 4)
        y = self.yaw.derivatives(t, 2)[..., 0]
        return FlatOutputs(t=t, p=d[0], v=d[1], a=d[2], j=d[3], s=d[4], yaw=y[0], yaw_rate=y[1], yaw_acc=y[2])


def read_columns(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of an rpg-format CSV by header name, each (N,)."""
    with Path(path).open() as f:
        header = [h.strip() for h in f.readline().split(",")]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header) if name}


def consistent_positions(t: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray, half: int) -> np.ndarray:
    """Positions (N, 3) whose differences are the exact integral of the cubic Hermite velocity
    through (v, a), corrected towards ``p`` by its smoothed residual (local quadratic fit over
    ``half`` samples either side), so rounding in p cannot create jerk."""
    h = np.diff(t)[:, None]
    dp = 0.5 * h * (v[:-1] + v[1:]) + h**2 * (a[:-1] - a[1:]) / 12.0
    p_int = p[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(dp, axis=0)])
    return p_int + local_derivatives(t, p - p_int, half, order=2)[0]


def load_csv(
    path: str | Path,
    derivative_window_s: float = 0.05,
    knot_spacing_s: float = 0.05,
    drift_window_s: float = 0.5,
    glitch_window_s: float = 0.3,
    glitch_threshold: float = np.radians(20.0),
) -> SampledTrajectory:
    """Read an rpg-format trajectory (module doc). Time is shifted to start at 0; samples
    must have strictly increasing ``t``.

    derivative_window_s: half-width of the local fits that supply missing v/a and the yaw
    derivatives. knot_spacing_s: least interval between interpolation knots (the first and
    last sample are always knots). drift_window_s: half-width of the correction of
    integrated positions towards the file's. glitch_window_s, glitch_threshold: Hampel
    filter on yaw (s, rad).
    """
    cols = read_columns(path)
    missing = [k for k in ("t", "p_x", "p_y", "p_z") if k not in cols]
    if missing:
        raise ValueError(f"{path}: missing required column(s) {missing}")
    t = cols["t"] - cols["t"][0]
    if np.any(np.diff(t) <= 0.0):
        raise ValueError(f"{path}: time column must be strictly increasing")
    dt = float(np.median(np.diff(t)))
    half = max(2, int(round(derivative_window_s / dt)))
    vec = lambda prefix: np.stack([cols[f"{prefix}{a}"] for a in _XYZ], axis=-1) if all(f"{prefix}{a}" in cols for a in _XYZ) else None  # noqa: E731
    p = vec("p_")
    v, a = vec("v_"), vec("a_lin_")
    if v is None:
        v = local_derivatives(t, p, half)[1]
    if a is None:
        a = local_derivatives(t, v, half)[1]
    if all(k in cols for k in ("q_w", "q_x", "q_y", "q_z")):
        q = np.stack([cols["q_w"], cols["q_x"], cols["q_y"], cols["q_z"]], axis=-1)
        yaw = remove_glitches(np.unwrap(twist_yaw(q)), max(2, int(round(glitch_window_s / dt))), glitch_threshold)
        # The fit supplies only the derivatives; the samples keep the file's yaw.
        _, yaw_rate, yaw_acc = (x[:, 0] for x in local_derivatives(t, yaw[:, None], half))
    else:
        yaw = yaw_rate = yaw_acc = np.zeros(len(t))
    p = consistent_positions(t, p, v, a, max(1, int(round(drift_window_s / dt))))
    step = max(1, int(round(knot_spacing_s / dt)))
    keep = np.unique(np.append(np.arange(0, len(t), step), len(t) - 1))
    # Drop a knot that would sit closer than half a spacing before the final sample.
    keep = keep[(keep == len(t) - 1) | (t[keep] < t[-1] - 0.5 * step * dt)]
    return SampledTrajectory(*(x[keep] for x in (t, p, v, a, yaw, yaw_rate, yaw_acc)), name=Path(path).stem)


def export_csv(traj: Trajectory, path: str | Path, dt: float = 0.01, params: VehicleParams | None = None) -> None:
    """Write ``traj`` sampled every ``dt`` s in the full rpg column order.

    ``u_1..u_4`` are the rotor thrusts (N) that produce the reference collective thrust and
    the torque ``J ω̇ + ω × J ω`` for ``params`` (default vehicle), in the rotor order of
    ``offboard.model`` (PX4 quad-X), without clipping to the rotor limits.
    """
    params = params or VehicleParams()
    ref = traj.sample(traj.times(dt))
    J = params.inertia_matrix
    torque = ref.omega_dot @ J.T + np.cross(ref.omega, ref.omega @ J.T)
    wrench = np.column_stack([params.mass * ref.thrust, torque])
    u = np.linalg.solve(allocation_matrix(params), wrench.T).T
    data = np.column_stack([ref.t, ref.p, ref.q, ref.v, ref.omega, ref.a, ref.omega_dot, u, ref.j, ref.s])
    np.savetxt(path, data, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.10g")
