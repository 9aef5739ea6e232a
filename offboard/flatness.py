"""Differential flatness of the quadrotor (Mellinger & Kumar 2011), vectorised over N samples.

From the flat outputs (position derivatives up to snap, yaw up to its second derivative)
follow the mass-normalised collective thrust, the attitude, the body rates and the body
angular accelerations, all analytically:

    t = a + g e_z,   c = |t|,   z_b = t / c                        (thrust along body +z)
    ż_b = (j − (z_b·j) z_b) / c                                    (= h_ω of Mellinger)
    z̈_b = (s − c̈ z_b − 2 ċ ż_b) / c,   ċ = z_b·j,  c̈ = ż_b·j + z_b·s

Attitude construction (why not Euler angles or a projected heading): the attitude is the
*tilt-then-twist* rotation ``q = q_tilt(z_b) ⊗ q_z(ψ)``: first a rotation by ψ about body
z, then the shortest rotation carrying e_z onto z_b. Building x_b by projecting the
heading ``[cos ψ, sin ψ, 0]`` onto the plane ⟂ z_b is singular when the thrust is
horizontal *along* the heading (pitch ±90°, which a Split-S passes through); Mellinger's
``y_c × z_b`` is singular at roll ±90° (a hard coordinated turn). The tilt-twist
construction is smooth for every tilt below 180°: its only singular attitude is thrust
pointing straight down. For a purely pitched or purely rolled vehicle ψ equals the ZYX
yaw; in general ψ is the twist angle ``2·atan2(q_z, q_w)`` (``twist_yaw``), which is what
``reference_from_flat`` inverts exactly.

Rates follow from quaternion derivatives, ``ω = 2 vec(q* ⊗ q̇)`` and
``ω̇ = 2 vec(q* ⊗ q̈)`` (the scalar part of ``q̇* ⊗ q̇`` is real, so it drops out), with
q̇, q̈ obtained analytically from ż_b, z̈_b, ψ̇, ψ̈ — no finite differences.
"""
from __future__ import annotations

import numpy as np

from estimator import quaternion as quat

from .model import GRAVITY
from .trajectory import FlatOutputs, Reference

# Below this collective thrust (m/s²) the body z axis is undefined (free fall); the
# attitude falls back to level and its derivatives to zero rather than dividing by ~0.
THRUST_MIN = 1e-3
# Below this value of |u|² = 2(1 + z_b·e_z) the tilt axis is undefined (thrust straight
# down); the tilt becomes a half turn about the heading axis with zero derivatives.
_TILT_EPS = 1e-9


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product, (N, k) x (N, k) -> (N, 1)."""
    return np.sum(a * b, axis=-1, keepdims=True)


def _unit_derivatives(u: np.ndarray, ud: np.ndarray, udd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``q = u/|u|`` and its first two time derivatives from those of u, all (N, k)."""
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    nd = _dot(u, ud) / n
    ndd = (_dot(ud, ud) + _dot(u, udd)) / n - nd**2 / n
    q = u / n
    qd = ud / n - u * nd / n**2
    qdd = udd / n - 2.0 * ud * nd / n**2 - u * ndd / n**2 + 2.0 * u * nd**2 / n**3
    return q, qd, qdd


def thrust_axis(a: np.ndarray, j: np.ndarray, s: np.ndarray, gravity: float = GRAVITY):
    """Collective thrust and body z axis with derivatives.

    a, j, s: (N, 3) world ENU acceleration, jerk, snap. Returns ``c`` (N,) mass-normalised
    thrust (m/s²) and ``z, zd, zdd`` (N, 3): body z in world and its first two time
    derivatives. In free fall (c < THRUST_MIN) z is e_z and its derivatives are zero.
    """
    t = a + np.array([0.0, 0.0, gravity])
    c = np.linalg.norm(t, axis=-1, keepdims=True)
    ok = c > THRUST_MIN
    cs = np.where(ok, c, 1.0)
    z = np.where(ok, t / cs, np.array([0.0, 0.0, 1.0]))
    cd = _dot(z, j)
    zd = np.where(ok, (j - cd * z) / cs, 0.0)
    cdd = _dot(zd, j) + _dot(z, s)
    zdd = np.where(ok, (s - cdd * z - 2.0 * cd * zd) / cs, 0.0)
    return c[:, 0], z, zd, zdd


def attitude_from_thrust_axis(
    z: np.ndarray, zd: np.ndarray, zdd: np.ndarray, yaw: np.ndarray, yaw_rate: np.ndarray, yaw_acc: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tilt-twist attitude ``q_tilt(z) ⊗ q_z(yaw)`` with body rates and angular accelerations.

    z, zd, zdd: (N, 3) unit body z axis (world) and derivatives; yaw, yaw_rate, yaw_acc: (N,).
    Returns q (N, 4) body -> world (continuous in time: no sign normalisation), omega and
    omega_dot (N, 3) in body FLU.
    """
    # The shortest rotation e_z -> z is the unit quaternion ∝ [1 + z·e_z, e_z × z].
    u = np.stack([1.0 + z[:, 2], -z[:, 1], z[:, 0], np.zeros(len(z))], axis=-1)
    ud = np.stack([zd[:, 2], -zd[:, 1], zd[:, 0], np.zeros(len(z))], axis=-1)
    udd = np.stack([zdd[:, 2], -zdd[:, 1], zdd[:, 0], np.zeros(len(z))], axis=-1)
    inverted = (np.sum(u * u, axis=-1) < _TILT_EPS)[:, None]
    half_turn = np.stack([np.zeros(len(z)), np.cos(yaw), np.sin(yaw), np.zeros(len(z))], axis=-1)
    u = np.where(inverted, half_turn, u)
    ud = np.where(inverted, 0.0, ud)
    udd = np.where(inverted, 0.0, udd)
    qt, qtd, qtdd = _unit_derivatives(u, ud, udd)

    h = 0.5 * yaw
    cos_h, sin_h = np.cos(h), np.sin(h)
    zero = np.zeros_like(h)
    qy = np.stack([cos_h, zero, zero, sin_h], axis=-1)
    dqy = np.stack([-sin_h, zero, zero, cos_h], axis=-1)  # d qy / d yaw, times 2
    qyd = 0.5 * yaw_rate[:, None] * dqy
    qydd = 0.5 * yaw_acc[:, None] * dqy - 0.25 * (yaw_rate**2)[:, None] * qy

    q = quat.multiply(qt, qy)
    qd = quat.multiply(qtd, qy) + quat.multiply(qt, qyd)
    qdd = quat.multiply(qtdd, qy) + 2.0 * quat.multiply(qtd, qyd) + quat.multiply(qt, qydd)
    qc = quat.conjugate(q)
    omega = 2.0 * quat.multiply(qc, qd)[:, 1:]
    omega_dot = 2.0 * quat.multiply(qc, qdd)[:, 1:]
    return q, omega, omega_dot


def twist_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw ψ of the tilt-twist decomposition ``q = q_tilt ⊗ q_z(ψ)``, (..., 4) -> (...), in (-π, π].

    With the tilt axis horizontal, the z and w components of ``q_tilt ⊗ q_z(ψ)`` are
    ``s_w·[sin ψ/2, cos ψ/2]``, hence ψ = 2·atan2(q_z, q_w). Undefined only for thrust
    straight down (q_w = q_z = 0).
    """
    q = np.asarray(q, dtype=float)
    return quat.wrap_angle(2.0 * np.arctan2(q[..., 3], q[..., 0]))


def reference_from_flat(flat: FlatOutputs, gravity: float = GRAVITY) -> Reference:
    """Full reference state (attitude, rates, angular acceleration, thrust) from flat outputs.

    All fields (N,) or (N, k) as documented on ``Reference``; frames world ENU / body FLU.
    """
    c, z, zd, zdd = thrust_axis(flat.a, flat.j, flat.s, gravity)
    yaw = np.asarray(flat.yaw, dtype=float)
    q, omega, omega_dot = attitude_from_thrust_axis(
        z, zd, zdd, yaw, np.asarray(flat.yaw_rate, dtype=float), np.asarray(flat.yaw_acc, dtype=float)
    )
    return Reference(
        t=flat.t, p=flat.p, v=flat.v, a=flat.a, j=flat.j, s=flat.s, yaw=yaw,
        q=q, omega=omega, omega_dot=omega_dot, thrust=c,
    )
