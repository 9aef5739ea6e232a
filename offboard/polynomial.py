"""Minimum-snap piecewise polynomials through waypoints, with limit-driven time allocation.

Spline. Minimising ∫ |p⁽⁴⁾|² dt over piecewise functions that pass through the waypoints,
with rest-to-rest ends (v = a = j = 0), has a closed-form optimum: by the Euler–Lagrange
equation every piece is a polynomial of degree 7 and the optimum is C⁶ at interior
waypoints (derivatives 1-3 are free there, and stationarity in them makes 4-6 continuous;
de Boor's result for ∫(f⁽ᵏ⁾)² splines, k = 4). So instead of setting up the QP and its
KKT system, the coefficients come from one square linear system of size 8M (M segments):
2M position conditions, 6(M−1) continuity conditions, 3 + 3 boundary conditions. Each piece
is stored in normalised time τ = (t − t_i)/T_i ∈ [0, 1] to keep the system well conditioned.

Time allocation. Segment durations start from a trapezoid-profile guess and are then scaled
per segment by its violation ratio r_i = max(max|v|/v_max, sqrt(max|a|/a_max), k_c) (time
scaling by r divides speed by r and acceleration by r²; k_c is the slow-down that keeps the
collective thrust above a floor) until every segment touches its own active limit; a final
uniform scaling makes the worst segment touch its limit exactly, so no limit is exceeded.

Yaw. Yaw follows the direction of horizontal travel: at each waypoint the heading is that
of ``v_xy + κ·d̂`` (v from the position spline, d̂ the horizontal chord direction through the
neighbouring waypoints, κ = ``heading_blend_speed``), so the heading is the velocity
direction at speed and falls smoothly back to the path direction at rest (start, end,
vertical manoeuvres). The unwrapped knot headings are interpolated by a 1-D minimum-snap
spline on the same knots, which gives yaw rate and acceleration analytically and keeps
them continuous; the vehicle yaws through corners instead of snapping its heading when
the horizontal speed passes through zero.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from math import factorial

import numpy as np

from .model import GRAVITY
from .trajectory import FlatOutputs, Trajectory

ORDER = 7  # polynomial degree of every piece
N_COEFF = ORDER + 1
CONTINUITY = 6  # interior waypoints are C⁶ (the min-snap optimum)
REST_DERIVATIVES = 3  # v = a = j = 0 at both ends
# Largest per-iteration change of a segment duration in time allocation.
_MAX_STEP = 1.25
# Uniform rescales tried to make an iterate feasible.
_FEASIBILITY_STEPS = 4


def _basis(r: int, tau: np.ndarray) -> np.ndarray:
    """Row vectors of d^r/dτ^r [1, τ, ..., τ^7] at ``tau`` (K,), shape (K, 8)."""
    tau = np.atleast_1d(np.asarray(tau, dtype=float))
    k = np.arange(N_COEFF)
    fac = np.array([factorial(i) / factorial(i - r) if i >= r else 0.0 for i in k])
    exponent = np.maximum(k - r, 0)
    return fac * tau[:, None] ** exponent


# Basis rows at the two ends of a piece, derivatives 0..CONTINUITY: (CONTINUITY+1, 8).
_B0 = np.concatenate([_basis(r, 0.0) for r in range(CONTINUITY + 1)])
_B1 = np.concatenate([_basis(r, 1.0) for r in range(CONTINUITY + 1)])


def min_snap_coefficients(waypoints: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Coefficients of the rest-to-rest minimum-snap spline.

    waypoints: (M+1, D) values at the knots; durations: (M,) segment lengths (s).
    Returns (M, 8, D): piece i is ``Σ_k c[i, k] τ^k`` with ``τ = (t − t_i)/T_i``.
    """
    w = np.asarray(waypoints, dtype=float)
    T = np.asarray(durations, dtype=float)
    m = len(T)
    A = np.zeros((N_COEFF * m, N_COEFF * m))
    b = np.zeros((N_COEFF * m, w.shape[1]))
    row = 0
    for i in range(m):  # system assembly: M is a handful of segments, not a sampling path
        cols = slice(N_COEFF * i, N_COEFF * (i + 1))
        A[row, cols], b[row] = _B0[0], w[i]
        A[row + 1, cols], b[row + 1] = _B1[0], w[i + 1]
        row += 2
    for i in range(1, m):
        prev = slice(N_COEFF * (i - 1), N_COEFF * i)
        cur = slice(N_COEFF * i, N_COEFF * (i + 1))
        for r in range(1, CONTINUITY + 1):
            # d^r/dt^r = T^-r d^r/dτ^r; the row is scaled by T_prev^r to stay O(1).
            A[row, prev] = _B1[r]
            A[row, cur] = -((T[i - 1] / T[i]) ** r) * _B0[r]
            row += 1
    for r in range(1, REST_DERIVATIVES + 1):
        A[row, 0:N_COEFF] = _B0[r]
        A[row + 1, N_COEFF * (m - 1):] = _B1[r]
        row += 2
    return np.linalg.solve(A, b).reshape(m, N_COEFF, w.shape[1])


@dataclass(frozen=True)
class PiecewisePolynomial:
    """A spline in normalised-time form: ``coeffs`` (M, 8, D), ``durations`` (M,)."""

    coeffs: np.ndarray
    durations: np.ndarray

    @property
    def knots(self) -> np.ndarray:
        """Knot times (M+1,), starting at 0."""
        return np.concatenate([[0.0], np.cumsum(self.durations)])

    def derivatives(self, t: np.ndarray, n: int) -> np.ndarray:
        """Derivatives 0..n at times ``t`` (K,), shape (n+1, K, D); clamped to the knot span."""
        knots = self.knots
        t = np.clip(np.asarray(t, dtype=float), 0.0, knots[-1])
        idx = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(self.durations) - 1)
        T = self.durations[idx]
        tau = (t - knots[idx]) / T
        c = self.coeffs[idx]  # (K, 8, D)
        return np.stack([np.einsum("kc,kcd->kd", _basis(r, tau), c) / T[:, None] ** r for r in range(n + 1)])

    def segment_times(self, n_per_segment: int) -> np.ndarray:
        """Times on a uniform τ grid including both ends of every segment, (M, n_per_segment)."""
        tau = np.linspace(0.0, 1.0, n_per_segment)
        return self.knots[:-1, None] + tau[None, :] * self.durations[:, None]


@dataclass(frozen=True)
class TimeAllocation:
    """Limits and iteration settings for segment-time allocation (SI)."""

    v_max: float = field(default=5.0, metadata={"range": (0.1, 50.0), "unit": "m/s"})
    a_max: float = field(default=10.0, metadata={"range": (0.1, 100.0), "unit": "m/s^2"})
    # Floor on the mass-normalised collective thrust c = |a + g e_z|. Body rates grow as
    # |j_⊥|/c, so push-overs that approach free fall make the attitude flip; slowing a
    # segment pulls c back towards g.
    thrust_min: float = field(default=0.0, metadata={"range": (0.0, 9.0), "unit": "m/s^2"})
    iterations: int = field(default=60, metadata={"range": (1, 1000)})
    # Stop once every segment's violation ratio is within this of 1.
    tolerance: float = field(default=0.02, metadata={"range": (1e-4, 0.5)})
    # Exponent on the ratio per iteration (<1 damps the coupling between neighbours).
    gain: float = field(default=0.7, metadata={"range": (0.05, 1.0)})
    samples_per_segment: int = field(default=128, metadata={"range": (8, 4096)})
    heading_blend_speed: float = field(default=1.0, metadata={"range": (0.01, 20.0), "unit": "m/s"})
    # Ceiling on the mass-normalised collective thrust: what the vehicle can produce, less
    # the margin its controller needs for feedback and model error. None: unbounded.
    thrust_max: float | None = field(default=None, metadata={"range": (9.9, 200.0), "unit": "m/s^2"})
    # Largest downward acceleration (m/s²). Below -g the thrust axis must point under the
    # horizon (the vehicle flies inverted), where any yaw-parametrised attitude has its
    # singular direction and the body rates spike; None: unbounded.
    a_down_max: float | None = field(default=None, metadata={"range": (0.1, 100.0), "unit": "m/s^2"})
    # Lowest altitude the path may reach (world z, m); None: unbounded. Free interior
    # velocities let a minimum-snap path swing far below its waypoints between two low
    # gates, into the ground.
    z_min: float | None = None


def heading_knots(waypoints: np.ndarray, spline: PiecewisePolynomial, blend_speed: float) -> np.ndarray:
    """Unwrapped heading (rad) at every knot, (M+1,): direction of ``v_xy + κ·d̂`` (see module doc)."""
    w = np.asarray(waypoints, dtype=float)
    v = spline.derivatives(spline.knots, 1)[1][:, :2]
    chord = np.gradient(w[:, :2], axis=0)
    norm = np.linalg.norm(chord, axis=-1, keepdims=True)
    h = v + blend_speed * chord / np.where(norm > 0.0, norm, 1.0)
    return np.unwrap(np.arctan2(h[:, 1], h[:, 0]))


class PolynomialTrajectory(Trajectory):
    """A position spline (D = 3, world ENU) with a yaw spline (D = 1) on the same knots or a
    constant yaw."""

    def __init__(self, position: PiecewisePolynomial, yaw: PiecewisePolynomial | float, name: str = "polynomial"):
        self.position = position
        self.yaw = yaw
        self.name = name

    @property
    def duration(self) -> float:
        return float(self.position.knots[-1])

    @property
    def waypoint_times(self) -> np.ndarray:
        """Times (M+1,) at which the trajectory passes its waypoints."""
        return self.position.knots

    def flat(self, t: np.ndarray) -> FlatOutputs:
        d = self.position.derivatives(t, 4)
        if isinstance(self.yaw, PiecewisePolynomial):
            y = self.yaw.derivatives(t, 2)[..., 0]
        else:
            y = np.zeros((3, len(t)))
            y[0] = self.yaw
        return FlatOutputs(t=t, p=d[0], v=d[1], a=d[2], j=d[3], s=d[4], yaw=y[0], yaw_rate=y[1], yaw_acc=y[2])


def _build(w: np.ndarray, T: np.ndarray, yaw: float | None, alloc: TimeAllocation, name: str) -> PolynomialTrajectory:
    spline = PiecewisePolynomial(min_snap_coefficients(w, T), T)
    if yaw is None:
        psi = heading_knots(w, spline, alloc.heading_blend_speed)
        return PolynomialTrajectory(spline, PiecewisePolynomial(min_snap_coefficients(psi[:, None], T), T), name)
    return PolynomialTrajectory(spline, float(yaw), name)


def _thrust_bound_ratio(a: np.ndarray, c: np.ndarray, bound: float, gravity: float, floor: bool) -> np.ndarray:
    """Time-scale factor k >= 1 that brings each sample's thrust c = |a + g e_z| back to
    ``bound`` from below (``floor``) or above (ceiling), (N,); 0 where it is within.

    Slowing down by k maps a -> x a with x = 1/k², and |x a + g e_z|² = bound² is a quadratic
    in x. Since c(0) = g lies inside the bounds, the crossing in (0, 1) is its smaller root
    for a floor and its larger root for a ceiling.
    """
    a2 = np.sum(a * a, axis=-1)
    az = a[:, 2]
    disc = np.maximum((gravity * az) ** 2 - a2 * (gravity**2 - bound**2), 0.0)
    root = -np.sqrt(disc) if floor else np.sqrt(disc)
    x = (-gravity * az + root) / np.where(a2 > 0.0, a2, 1.0)
    violated = c < bound if floor else c > bound
    return np.where(violated, 1.0 / np.sqrt(np.clip(x, 1e-6, 1.0)), 0.0)


def _violation_ratios(spline: PiecewisePolynomial, alloc: TimeAllocation, gravity: float) -> np.ndarray:
    """Per segment r_i = max(max|v|/v_max, sqrt(max|a|/a_max), thrust-floor factor), (M,).

    Time scaling by k divides v by k and a by k², hence the root on a. None of the limits
    depends on yaw, so only the position spline is needed.
    """
    t = spline.segment_times(alloc.samples_per_segment)
    _, v, a = spline.derivatives(t.ravel(), 2)
    c = np.linalg.norm(a + np.array([0.0, 0.0, gravity]), axis=-1)
    ratios = [
        np.linalg.norm(v, axis=-1) / alloc.v_max,
        np.sqrt(np.linalg.norm(a, axis=-1) / alloc.a_max),
        _thrust_bound_ratio(a, c, alloc.thrust_min, gravity, floor=True),
    ]
    if alloc.thrust_max is not None:
        ratios.append(_thrust_bound_ratio(a, c, alloc.thrust_max, gravity, floor=False))
    if alloc.a_down_max is not None:
        ratios.append(np.sqrt(np.maximum(-a[:, 2], 0.0) / alloc.a_down_max))
    return np.maximum.reduce(ratios).reshape(t.shape).max(axis=-1)


def plan_min_snap(
    waypoints: np.ndarray,
    alloc: TimeAllocation,
    yaw: float | None = None,
    name: str = "polynomial",
    gravity: float = GRAVITY,
) -> PolynomialTrajectory:
    """Rest-to-rest minimum-snap trajectory through ``waypoints`` (M+1, 3) world ENU, with
    segment durations allocated to the limits of ``alloc``.

    ``yaw=None`` makes yaw follow the direction of travel (module doc); a float holds it.
    With ``alloc.z_min`` set, every segment that dips below it gets its chord midpoint as an
    extra waypoint and the plan is redone (corridor constraint by waypoint insertion), until
    none does; the given waypoints are all still passed.
    """
    w = np.asarray(waypoints, dtype=float)
    for _ in range(_MAX_INSERTION_ROUNDS):
        T = _allocate_times(w, alloc, gravity)
        if alloc.z_min is None:
            break
        spline = PiecewisePolynomial(min_snap_coefficients(w, T), T)
        low = _segments_below(spline, alloc.z_min, alloc.samples_per_segment)
        if not low.any():
            break
        mids = 0.5 * (w[:-1] + w[1:])
        w = np.insert(w, np.flatnonzero(low) + 1, mids[low], axis=0)
    else:
        raise ValueError(f"cannot keep the path above z = {alloc.z_min} m through these waypoints")
    traj = _build(w, T, yaw, alloc, name)
    traj.gravity = gravity
    return traj


_MAX_INSERTION_ROUNDS = 8


def _segments_below(spline: PiecewisePolynomial, z_min: float, samples: int) -> np.ndarray:
    """Mask (M,) of the segments whose altitude goes below ``z_min``."""
    u = np.linspace(0.0, 1.0, samples)
    t = (spline.knots[:-1, None] + np.diff(spline.knots)[:, None] * u).ravel()
    z = spline.derivatives(t, 0)[0][:, 2].reshape(-1, samples)
    return z.min(axis=1) < z_min


def _allocate_times(w: np.ndarray, alloc: TimeAllocation, gravity: float) -> np.ndarray:
    """Segment durations (M,) meeting the limits of ``alloc``.

    Durations are scaled per segment by their violation ratio. Each iterate is made feasible
    by a uniform rescale by its worst ratio, and the feasible iterate of least total
    duration is returned: a segment whose peak sits at a knot is driven by its neighbours,
    and stretching it does not lower that peak, so the raw iteration may drift.
    """
    dist = np.linalg.norm(np.diff(w, axis=0), axis=-1)
    if np.any(dist <= 0.0):
        raise ValueError("consecutive waypoints must differ")
    # Trapezoidal rest-to-rest time per segment: a first guess of the right order.
    T = dist / alloc.v_max + alloc.v_max / alloc.a_max
    ratios = lambda T: _violation_ratios(PiecewisePolynomial(min_snap_coefficients(w, T), T), alloc, gravity)  # noqa: E731
    best = None
    for _ in range(alloc.iterations):
        r = ratios(T)
        feasible = T * r.max()
        # Slowing down can itself break the thrust floor (an acceleration of more than 2 g
        # downwards passes through free fall when scaled down), so re-check and rescale.
        for _ in range(_FEASIBILITY_STEPS):
            r_f = ratios(feasible).max()
            if r_f <= 1.0 + 1e-6:
                break
            feasible = feasible * r_f
        if best is None or feasible.sum() < best.sum():
            best = feasible
        if np.all(np.abs(r - 1.0) < alloc.tolerance):
            break
        T = T * np.clip(r, 1.0 / _MAX_STEP, _MAX_STEP) ** alloc.gain
    # v and a scale exactly under the rescale, so the worst segment touches its limit.
    return best
