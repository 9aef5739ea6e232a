"""Rigid-body quadrotor world: four lagged rotors, rotor drag, gravity, a ground plane.

The state is one plain float64 vector ``x`` (17,) so that the integration can run under
numba: ``p`` (3) ENU m, ``v`` (3) ENU m/s, ``q`` (4) Hamilton body -> world, ``omega`` (3)
body FLU rad/s, ``f`` (4) rotor thrusts N in ``offboard.model`` rotor order. Rotor thrust
follows its target with the first-order motor lag; collective thrust and torques come from
``offboard.model.allocation_matrix``.

numba is used (here and in ``fc``/``vehicle``) because the 1 kHz RK4 + motor + rate-loop
loop costs tens of microseconds per step in numpy on 3-vectors, far from the >= 20x real
time the experiments need; the jitted kernels work on flat arrays and are cached on disk
(``cache=True``) so that only the first run on a machine pays for compilation. numba's
cache does not track functions called across modules: after editing a kernel here, clear
``sitl/__pycache__`` if a caller in another module still behaves like the old code.

Ground: the plane z = 0 under the body origin. Touching it faster than
``GroundConfig.crash_vertical_speed`` or tilted more than ``crash_tilt`` is a crash, which
is permanent; otherwise the vehicle rests there (held level at its heading, no sinking)
until the thrust's vertical component exceeds its weight.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from offboard.model import VehicleParams, allocation_matrix

P = slice(0, 3)
V = slice(3, 6)
Q = slice(6, 10)
W = slice(10, 13)
F = slice(13, 17)
STATE_SIZE = 17

# A truth row, what sensors sample: the state, world acceleration, body specific force.
ROW_ACCEL = slice(17, 20)
ROW_SPECIFIC_FORCE = slice(20, 23)
ROW_SIZE = 23

# World-parameter vector layout (see ``world_parameters``).
_MASS, _G, _JX, _JY, _JZ, _DX, _DY, _DZ, _TAU, _CRASH_VZ, _CRASH_COS_TILT = range(11)
N_WORLD_PARAMS = 11

# Contact vector layout: flags stored as 0.0 / 1.0.
ON_GROUND, CRASHED = 0, 1


@dataclass(frozen=True)
class GroundConfig:
    """Crash thresholds at ground contact."""

    crash_vertical_speed: float = field(default=1.0, metadata={"range": (0.05, 50.0), "unit": "m/s"})
    crash_tilt: float = field(default=np.radians(35.0), metadata={"range": (0.01, np.pi), "unit": "rad"})


def world_parameters(vehicle: VehicleParams, ground: GroundConfig) -> np.ndarray:
    """Flat parameter vector the kernels read, (N_WORLD_PARAMS,)."""
    prm = np.zeros(N_WORLD_PARAMS)
    prm[_MASS] = vehicle.mass
    prm[_G] = vehicle.gravity
    prm[_JX : _JZ + 1] = vehicle.inertia
    prm[_DX : _DZ + 1] = vehicle.rotor_drag
    prm[_TAU] = vehicle.motor_time_constant
    prm[_CRASH_VZ] = ground.crash_vertical_speed
    prm[_CRASH_COS_TILT] = np.cos(ground.crash_tilt)
    return prm


@numba.njit(cache=True)
def rotation(q: np.ndarray, R: np.ndarray) -> None:
    """Write the body -> world rotation matrix of unit quaternion ``q`` (4,) into ``R`` (3, 3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@numba.njit(cache=True)
def _linear_accel(x: np.ndarray, prm: np.ndarray, R: np.ndarray, a: np.ndarray) -> None:
    """World acceleration (3,) of free flight: thrust along body z, rotor drag, gravity."""
    thrust = x[13] + x[14] + x[15] + x[16]
    vx, vy, vz = x[3], x[4], x[5]
    # Drag acts along body axes on the body-frame velocity: a = -R diag(d) R^T v.
    vb0 = R[0, 0] * vx + R[1, 0] * vy + R[2, 0] * vz
    vb1 = R[0, 1] * vx + R[1, 1] * vy + R[2, 1] * vz
    vb2 = R[0, 2] * vx + R[1, 2] * vy + R[2, 2] * vz
    db0, db1, db2 = prm[_DX] * vb0, prm[_DY] * vb1, prm[_DZ] * vb2
    tm = thrust / prm[_MASS]
    for i in range(3):
        a[i] = R[i, 2] * tm - (R[i, 0] * db0 + R[i, 1] * db1 + R[i, 2] * db2)
    a[2] -= prm[_G]


@numba.njit(cache=True)
def _derivative(x: np.ndarray, f_target: np.ndarray, prm: np.ndarray, A: np.ndarray,
                R: np.ndarray, a: np.ndarray, dx: np.ndarray) -> None:
    rotation(x[6:10], R)
    _linear_accel(x, prm, R, a)
    dx[0:3] = x[3:6]
    dx[3:6] = a
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    dx[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    dx[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    dx[8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    dx[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    tx = ty = tz = 0.0
    for i in range(4):
        f = x[13 + i]
        tx += A[1, i] * f
        ty += A[2, i] * f
        tz += A[3, i] * f
    jx, jy, jz = prm[_JX], prm[_JY], prm[_JZ]
    # Euler's equation J w' = tau - w x (J w).
    dx[10] = (tx - (wy * jz * wz - wz * jy * wy)) / jx
    dx[11] = (ty - (wz * jx * wx - wx * jz * wz)) / jy
    dx[12] = (tz - (wx * jy * wy - wy * jx * wx)) / jz
    tau = prm[_TAU]
    for i in range(4):
        dx[13 + i] = (f_target[i] - x[13 + i]) / tau if tau > 0.0 else 0.0


@numba.njit(cache=True)
def _level_at_heading(x: np.ndarray) -> None:
    """Replace the attitude by the pure yaw rotation with the same body-x heading."""
    w, qx, qy, z = x[6], x[7], x[8], x[9]
    yaw = np.arctan2(2.0 * (w * z + qx * qy), 1.0 - 2.0 * (qy * qy + z * z))
    x[6] = np.cos(0.5 * yaw)
    x[7] = 0.0
    x[8] = 0.0
    x[9] = np.sin(0.5 * yaw)


@numba.njit(cache=True)
def step(x: np.ndarray, contact: np.ndarray, f_target: np.ndarray, h: float, prm: np.ndarray,
         A: np.ndarray, work: np.ndarray) -> bool:
    """Advance ``x`` (17,) by ``h`` seconds with rotor targets ``f_target`` (4,) N held.

    ``contact`` (2,) holds the on-ground and crashed flags; ``work`` (6, 17) is scratch.
    Returns True when this step touched down (a landing or a crash).
    """
    tau = prm[_TAU]
    if tau <= 0.0:
        x[13:17] = f_target
    if contact[ON_GROUND] > 0.0:
        # Resting: the rotors spin up exactly (linear ODE) while contact holds the body.
        if tau > 0.0:
            decay = np.exp(-h / tau)
            for i in range(4):
                x[13 + i] = f_target[i] + (x[13 + i] - f_target[i]) * decay
        if contact[CRASHED] == 0.0:
            # Level at rest, so the lift test is simply thrust against weight.
            if x[13] + x[14] + x[15] + x[16] > prm[_MASS] * prm[_G]:
                contact[ON_GROUND] = 0.0
        return False
    R = np.empty((3, 3))
    a = work[5, 0:3]
    k1, k2, k3, k4, xs = work[0], work[1], work[2], work[3], work[4]
    _derivative(x, f_target, prm, A, R, a, k1)
    xs[:] = x + 0.5 * h * k1
    _derivative(xs, f_target, prm, A, R, a, k2)
    xs[:] = x + 0.5 * h * k2
    _derivative(xs, f_target, prm, A, R, a, k3)
    xs[:] = x + h * k3
    _derivative(xs, f_target, prm, A, R, a, k4)
    x += (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    qn = np.sqrt(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2)
    x[6:10] /= qn
    if x[2] > 0.0:
        return False
    # Touchdown: judge the impact before contact removes the velocity.
    cos_tilt = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
    if -x[5] > prm[_CRASH_VZ] or cos_tilt < prm[_CRASH_COS_TILT]:
        contact[CRASHED] = 1.0
    contact[ON_GROUND] = 1.0
    x[2] = 0.0
    x[3:6] = 0.0
    x[10:13] = 0.0
    _level_at_heading(x)
    return True


@numba.njit(cache=True)
def accelerations(x: np.ndarray, contact: np.ndarray, prm: np.ndarray,
                  a_world: np.ndarray, specific_force: np.ndarray) -> None:
    """True world acceleration (3,) and body specific force (3,) = R^T (a - g_vec)."""
    R = np.empty((3, 3))
    rotation(x[6:10], R)
    if contact[ON_GROUND] > 0.0:
        a_world[:] = 0.0
    else:
        _linear_accel(x, prm, R, a_world)
    a0, a1, a2 = a_world[0], a_world[1], a_world[2] + prm[_G]
    for i in range(3):
        specific_force[i] = R[0, i] * a0 + R[1, i] * a1 + R[2, i] * a2


@numba.njit(cache=True)
def truth_row(x: np.ndarray, contact: np.ndarray, prm: np.ndarray, row: np.ndarray) -> None:
    """Fill ``row`` (ROW_SIZE,) with the state and its accelerations."""
    row[0:STATE_SIZE] = x
    accelerations(x, contact, prm, row[17:20], row[20:23])


@numba.njit(cache=True)
def _run_open_loop(x: np.ndarray, contact: np.ndarray, f_target: np.ndarray, h: float, n: int,
                   prm: np.ndarray, A: np.ndarray, work: np.ndarray) -> None:
    for _ in range(n):
        step(x, contact, f_target, h, prm, A, work)


class World:
    """The rigid body alone, driven by rotor thrust targets (no flight controller).

    ``state`` is the (17,) vector described in the module docstring; ``contact`` (2,) the
    on-ground / crashed flags.
    """

    def __init__(self, vehicle: VehicleParams, ground: GroundConfig = GroundConfig(),
                 rate_hz: float = 1000.0) -> None:
        self.vehicle = vehicle
        self.rate_hz = float(rate_hz)
        self.params = world_parameters(vehicle, ground)
        self.allocation = allocation_matrix(vehicle)
        self.state = np.zeros(STATE_SIZE)
        self.state[6] = 1.0
        self.contact = np.zeros(2)
        self.work = np.zeros((6, STATE_SIZE))
        self.t = 0.0

    def reset(self, position=(0.0, 0.0, 0.0), yaw: float = 0.0, velocity=(0.0, 0.0, 0.0),
              omega=(0.0, 0.0, 0.0), rotor_thrust=(0.0, 0.0, 0.0, 0.0), q: np.ndarray | None = None) -> None:
        """Set the state; a body origin at or below z = 0 starts resting on the ground."""
        x = self.state
        x[P] = position
        x[V] = velocity
        x[Q] = (np.cos(0.5 * yaw), 0.0, 0.0, np.sin(0.5 * yaw)) if q is None else q
        x[W] = omega
        x[F] = rotor_thrust
        self.contact[:] = 0.0
        if x[2] <= 0.0:
            x[2] = 0.0
            x[V] = 0.0
            x[W] = 0.0
            self.contact[ON_GROUND] = 1.0
            _level_at_heading(x)

    def run(self, rotor_target: np.ndarray, duration: float) -> None:
        """Integrate ``duration`` s (rounded to whole steps) with rotor targets (4,) N held."""
        n = int(round(duration * self.rate_hz))
        target = np.clip(np.asarray(rotor_target, dtype=float), 0.0, self.vehicle.rotor_thrust_max)
        _run_open_loop(self.state, self.contact, target, 1.0 / self.rate_hz, n,
                       self.params, self.allocation, self.work)
        self.t += n / self.rate_hz

    @property
    def on_ground(self) -> bool:
        return bool(self.contact[ON_GROUND])

    @property
    def crashed(self) -> bool:
        return bool(self.contact[CRASHED])

    def accelerations(self) -> tuple[np.ndarray, np.ndarray]:
        """(world acceleration (3,), body specific force (3,)) at the current state."""
        a, sf = np.zeros(3), np.zeros(3)
        accelerations(self.state, self.contact, self.params, a, sf)
        return a, sf
