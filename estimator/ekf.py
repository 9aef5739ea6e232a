"""The core error-state EKF: nominal-state propagation, covariance prediction, generic update.

Nominal state ``x`` is a flat tuple of 16 floats (kept as Python floats because the
per-sample propagation is scalar work that numpy's per-call overhead would dominate)::

    x = (p_e, p_n, p_u,  v_e, v_n, v_u,  q_w, q_x, q_y, q_z,  bg_x, bg_y, bg_z,  ba_x, ba_y, ba_z)

``p`` ENU position (m), ``v`` ENU velocity (m/s), ``q`` body(FLU) -> world(ENU) Hamilton
quaternion, ``bg`` gyro bias (rad/s), ``ba`` accelerometer bias (m/s²), both body frame.

Error state (15,), in the order ``[δp, δθ, δv, δb_g, δb_a]`` (slices ``P_, TH, V, BG, BA``)
where δθ is the *world-frame* attitude error: ``q_true = Exp(δθ) ⊗ q``. The world frame
makes δθ_z exactly "heading" and δθ_x,y exactly "tilt", which is what lets the magnetometer
and FC-attitude units be kept from touching each other's axes, and it makes the isotropic
IMU noise enter the covariance independently of the attitude.

An IMU sample is a 6-tuple ``(gx, gy, gz, ax, ay, az)``: instantaneous body rate (rad/s)
and specific force (m/s²). A step from sample ``u0`` at ``t0`` to ``u1`` at ``t1`` uses
their mean (trapezoidal rule), which removes the half-sample time shift a one-sided hold
would add (0.05 m/s of velocity error at 38 m/s² and 400 Hz). The steps of one filter
interval — one sample, or several when the IMU is down-sampled to the filter rate — are
integrated into increments (:func:`integrate`), and the filter predicts once per interval
(:func:`predict_mean`, :meth:`ErrorStateEKF.predict`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .measurements import ErrorBlock

GRAVITY = 9.80665
"""Standard gravity (m/s²); world gravity vector is ``(0, 0, -GRAVITY)`` in ENU."""

N_ERR = ErrorBlock.SIZE
P_, TH, V, BG, BA = (ErrorBlock.POSITION, ErrorBlock.ATTITUDE, ErrorBlock.VELOCITY, ErrorBlock.GYRO_BIAS,
                     ErrorBlock.ACCEL_BIAS)
YAW = 5
"""Index of δθ_z, the heading component of the world-frame attitude error."""
TILT = (3, 4)
"""Indices of δθ_x, δθ_y, the tilt components."""

State = tuple  # 16 floats, see module docstring
Imu = tuple  # 6 floats, see module docstring


@dataclass(frozen=True)
class NoiseParams:
    """Every noise coefficient of the filter, in physical units.

    Process noise is given as continuous spectral densities (the discrete covariance then
    scales with dt by construction); measurement noise as 1-σ values.
    """

    gyro_noise: float = field(default=8.7e-4, metadata={"range": (0.0, 1.0), "unit": "rad/s/sqrt(Hz)"})
    accel_noise: float = field(default=5.0e-3, metadata={"range": (0.0, 10.0), "unit": "m/s^2/sqrt(Hz)"})
    # Bias random walks of a consumer MEMS IMU in flight (PX4 EKF2's EKF2_GYR_B_NOISE and
    # EKF2_ACC_B_NOISE defaults): temperature, vibration rectification and g-sensitivity
    # move the biases far faster than a datasheet's bias instability at rest.
    gyro_bias_walk: float = field(default=1.0e-3, metadata={"range": (0.0, 100.0), "unit": "rad/s^2/sqrt(Hz)"})
    accel_bias_walk: float = field(default=3.0e-3, metadata={"range": (0.0, 10.0), "unit": "m/s^3/sqrt(Hz)"})
    # Extra unmodelled-dynamics noise directly on the error states; zero for a physical
    # model, non-zero only to express the thesis' additive Q matrices.
    position_walk: float = field(default=0.0, metadata={"range": (0.0, 10.0), "unit": "m/sqrt(s)"})
    attitude_walk: float = field(default=0.0, metadata={"range": (0.0, 1000.0), "unit": "rad/sqrt(s)"})
    velocity_walk: float = field(default=0.0, metadata={"range": (0.0, 1000.0), "unit": "m/s/sqrt(s)"})
    # Measurement noise.
    gnss_sigma_scale: float = field(default=1.0, metadata={"range": (0.0, 100.0)})
    gnss_sigma_floor: float = field(default=0.005, metadata={"range": (1e-4, 100.0), "unit": "m"})
    gnss_velocity_sigma: float = field(default=0.05, metadata={"range": (1e-3, 10.0), "unit": "m/s"})
    attitude_sigma: float = field(default=math.radians(0.5), metadata={"range": (1e-4, 1.0), "unit": "rad"})
    # The FC attitude comes from the same gyro as our prediction, so its errors are not
    # independent of ours; inflating its R is the honest first-order treatment.
    attitude_inflation: float = field(default=1.5, metadata={"range": (1.0, 100.0)})
    mag_sigma: float = field(default=0.05, metadata={"range": (1e-4, 1.0), "unit": "unit field"})


@dataclass(slots=True)
class Innovation:
    """A linearised measurement: ``residual`` (m,), ``H`` (m, 15) w.r.t. the error state,
    ``R`` (m, m), and ``frozen`` error indices the update is not allowed to correct.
    :meth:`ErrorStateEKF.correct` fills in ``S`` (m, m) and ``nis`` (the aid-source status)."""

    residual: np.ndarray
    H: np.ndarray
    R: np.ndarray
    frozen: tuple[int, ...] = ()
    S: np.ndarray | None = None
    nis: float = float("nan")


class Nominal:
    """Numpy view of a nominal state for the measurement models.

    ``omega`` is the bias-corrected body rate of the node's IMU sample, used to move the
    attitude from the node's time to a measurement's time of validity.
    """

    __slots__ = ("p", "v", "q", "gyro_bias", "accel_bias", "omega")

    def __init__(self, x: State, imu: Imu):
        a = np.array(x)
        self.p, self.v, self.q = a[0:3], a[3:6], a[6:10]
        self.gyro_bias, self.accel_bias = a[10:13], a[13:16]
        self.omega = np.array(imu[:3]) - self.gyro_bias

    def rotation_at(self, dt: float) -> np.ndarray:
        """Body -> world rotation matrix (3, 3) ``dt`` seconds after the node."""
        return _matrix(quat_mul(tuple(self.q), quat_exp(*(self.omega * dt))))

    def position_at(self, dt: float) -> np.ndarray:
        """ENU position (3,) ``dt`` seconds after the node (the acceleration term is below
        1e-4 m for the at most one IMU period that ``dt`` spans)."""
        return self.p + self.v * dt


# --- scalar quaternion helpers (hot path: Python floats, no numpy) --------------------

def quat_mul(p: tuple, q: tuple) -> tuple:
    """Hamilton product ``p ⊗ q`` of two 4-tuples."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_exp(rx: float, ry: float, rz: float) -> tuple:
    """Quaternion of the rotation vector ``(rx, ry, rz)``."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-8:
        s = 0.5 - angle * angle / 48.0  # sin(a/2)/a, exact to float precision here
        return (1.0 - angle * angle / 8.0, s * rx, s * ry, s * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * rx, s * ry, s * rz)


def cross_matrix(v: np.ndarray) -> np.ndarray:
    """``[v]x`` (3, 3) of one vector (3,); the scalar build beats the vectorised
    ``quaternion.skew`` by 10x for a single vector."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _matrix(q: tuple) -> np.ndarray:
    return np.array(_matrix_rows(q)).reshape(3, 3)


def _matrix_rows(q: tuple) -> list:
    """Row-major body -> world rotation matrix of a unit 4-tuple, as a flat list of 9."""
    w, x, y, z = q
    return [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]


Delta = tuple
"""IMU increments over one filter interval, integrated from the raw samples in the body
frame at the interval's start: ``(qw, qx, qy, qz, vx, vy, vz, px, py, pz, T)`` — the
rotation over the interval (a unit quaternion), the velocity and position increments
of the specific force (m/s, m) and the interval length ``T`` (s). Raw, i.e. without the
biases: the replay applies whatever bias estimate the state has then."""

DELTA_ZERO: Delta = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def integrate(d: Delta, u0: Imu, u1: Imu, dt: float) -> Delta:
    """``d`` extended by one IMU step from sample ``u0`` to ``u1`` (``dt`` s apart).

    The step uses the mean of the two samples (trapezoidal rule) and rotates the mean
    specific force with the mid-step attitude, composing the rotation of every sample
    exactly: integrated at the sample rate like this, the increments need no coning or
    sculling correction (those approximate this composition when only summed increments
    are available, EKF2's case). Scalars: this runs once per IMU sample.
    """
    qw, qx, qy, qz, vx, vy, vz, px, py, pz, T = d
    hd = 0.5 * dt
    dw, dx, dy, dz = quat_exp(hd * (u0[0] + u1[0]) * 0.5, hd * (u0[1] + u1[1]) * 0.5, hd * (u0[2] + u1[2]) * 0.5)
    mw = qw * dw - qx * dx - qy * dy - qz * dz
    mx = qw * dx + qx * dw + qy * dz - qz * dy
    my = qw * dy - qx * dz + qy * dw + qz * dx
    mz = qw * dz + qx * dy - qy * dx + qz * dw
    R = _matrix_rows((mw, mx, my, mz))
    ax = 0.5 * (u0[3] + u1[3])
    ay = 0.5 * (u0[4] + u1[4])
    az = 0.5 * (u0[5] + u1[5])
    fx = (R[0] * ax + R[1] * ay + R[2] * az) * dt
    fy = (R[3] * ax + R[4] * ay + R[5] * az) * dt
    fz = (R[6] * ax + R[7] * ay + R[8] * az) * dt
    ew = mw * dw - mx * dx - my * dy - mz * dz
    ex = mw * dx + mx * dw + my * dz - mz * dy
    ey = mw * dy - mx * dz + my * dw + mz * dx
    ez = mw * dz + mx * dy - my * dx + mz * dw
    n = 1.0 / math.sqrt(ew * ew + ex * ex + ey * ey + ez * ez)
    return (ew * n, ex * n, ey * n, ez * n, vx + fx, vy + fy, vz + fz,
            px + vx * dt + fx * hd, py + vy * dt + fy * hd, pz + vz * dt + fz * hd, T + dt)


def predict_mean(x: State, d: Delta) -> tuple[State, list, tuple]:
    """Propagate the nominal state over one filter interval of increments ``d``.

    Returns ``(x1, R_mid, a_w)``: the new state, the mid-interval rotation (flat row-major
    list of 9) and the bias-corrected mean specific force in world (3-tuple), the
    linearisation point of the transition matrix. The biases enter to first order, split
    symmetrically about the interval (``q1 = q Exp(-b_g T/2) ΔR Exp(-b_g T/2)``, the
    accelerometer bias rotated with the mid-interval attitude), which for a one-sample
    interval is the trapezoidal step with bias-corrected samples to second order.
    """
    px, py, pz, vx, vy, vz, qw, qx, qy, qz, bgx, bgy, bgz, bax, bay, baz = x
    rw, rx, ry, rz, dvx, dvy, dvz, dpx, dpy, dpz, T = d
    bw, bx, by, bz = quat_exp(-0.5 * T * bgx, -0.5 * T * bgy, -0.5 * T * bgz)
    # q_a = q ⊗ Exp(-b_g T/2): the start attitude the raw increments are applied to.
    aw = qw * bw - qx * bx - qy * by - qz * bz
    ax = qw * bx + qx * bw + qy * bz - qz * by
    ay = qw * by - qx * bz + qy * bw + qz * bx
    az = qw * bz + qx * by - qy * bx + qz * bw
    # Half of ΔR (the interval is far below a half turn, so rw > -1).
    s = 1.0 / math.sqrt(2.0 * (1.0 + rw))
    hw, hx, hy, hz = (1.0 + rw) * s, rx * s, ry * s, rz * s
    mw = aw * hw - ax * hx - ay * hy - az * hz
    mx = aw * hx + ax * hw + ay * hz - az * hy
    my = aw * hy - ax * hz + ay * hw + az * hx
    mz = aw * hz + ax * hy - ay * hx + az * hw
    A = _matrix_rows((aw, ax, ay, az))
    R = _matrix_rows((mw, mx, my, mz))
    rbx = R[0] * bax + R[1] * bay + R[2] * baz
    rby = R[3] * bax + R[4] * bay + R[5] * baz
    rbz = R[6] * bax + R[7] * bay + R[8] * baz
    dvwx = A[0] * dvx + A[1] * dvy + A[2] * dvz - rbx * T
    dvwy = A[3] * dvx + A[4] * dvy + A[5] * dvz - rby * T
    dvwz = A[6] * dvx + A[7] * dvy + A[8] * dvz - rbz * T
    hT2 = 0.5 * T * T
    # q1 = q_mid ⊗ ΔR^½ ⊗ Exp(-b_g T/2)
    ew = mw * hw - mx * hx - my * hy - mz * hz
    ex = mw * hx + mx * hw + my * hz - mz * hy
    ey = mw * hy - mx * hz + my * hw + mz * hx
    ez = mw * hz + mx * hy - my * hx + mz * hw
    fw = ew * bw - ex * bx - ey * by - ez * bz
    fx = ew * bx + ex * bw + ey * bz - ez * by
    fy = ew * by - ex * bz + ey * bw + ez * bx
    fz = ew * bz + ex * by - ey * bx + ez * bw
    n = 1.0 / math.sqrt(fw * fw + fx * fx + fy * fy + fz * fz)
    x1 = (
        px + vx * T + A[0] * dpx + A[1] * dpy + A[2] * dpz - rbx * hT2,
        py + vy * T + A[3] * dpx + A[4] * dpy + A[5] * dpz - rby * hT2,
        pz + vz * T + A[6] * dpx + A[7] * dpy + A[8] * dpz - rbz * hT2 - GRAVITY * hT2,
        vx + dvwx, vy + dvwy, vz + dvwz - GRAVITY * T,
        fw * n, fx * n, fy * n, fz * n,
        bgx, bgy, bgz, bax, bay, baz,
    )
    iT = 1.0 / T
    return x1, R, (dvwx * iT, dvwy * iT, dvwz * iT)


def _transition_index() -> np.ndarray:
    """Flat indices in Φ (15, 15) of its entries that vary (all but the identity).

    The exact exponential of the constant-coefficient error dynamics over dt (F is
    nilpotent of order 4) is ``I`` plus, with A = [a_w]x::

        Φ_pθ = -A dt²/2   Φ_pbg = A R dt³/6   Φ_pba = -R dt²/2   Φ_θbg = -R dt
        Φ_vθ = -A dt      Φ_vbg = A R dt²/2   Φ_vba = -R dt      Φ_pv = I dt
    """
    blocks = [(0, 1), (0, 3), (0, 4), (1, 3), (2, 1), (2, 3), (2, 4)]  # (row block, col block) in that order
    i, j = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    index = [((3 * rb + i) * N_ERR + 3 * cb + j).ravel() for rb, cb in blocks]
    index.append(np.arange(3) * N_ERR + 6 + np.arange(3))
    return np.concatenate(index)


_PHI_INDEX = _transition_index()
_PHI_SOURCE = np.concatenate([np.arange(9, 18), np.arange(18, 27), np.arange(9), np.arange(9), np.arange(9, 18),
                              np.arange(18, 27), np.arange(9), [27, 27, 27]])
"""For each entry of ``_PHI_INDEX``, its factor in ``[R, A, A R, 1]``."""
_EYE = np.eye(N_ERR)
DT_CACHE_SIZE = 32  # distinct step lengths whose Φ coefficients and Q are kept


class ErrorStateEKF:
    """The stateless filter mathematics shared by live filtering and re-propagation.

    State (nominal tuple + covariance) is owned by the caller (the history), so the same
    two functions, :meth:`predict` and :meth:`correct`, produce the live estimate and every
    replayed one — which is what makes delayed fusion exact.
    """

    def __init__(self, noise: NoiseParams):
        # Multiplier on the discrete process noise, set by online adaptation
        # (estimator.adaptation); 1 is the configured noise.
        self.q_scale = 1.0
        self.set_noise(noise)

    def set_noise(self, noise: NoiseParams) -> None:
        """Set the noise parameters (online adaptation replaces them): Q(dt) =
        [dt, dt², dt³] @ _q_basis (flat) gives the process noise of any step length, and the
        per-dt cache built from the old basis goes with it."""
        self.noise = n = noise
        sa2, sg2 = n.accel_noise ** 2, n.gyro_noise ** 2
        eye = np.eye(3)
        Q = np.zeros((3, N_ERR, N_ERR))
        Q[0, P_, P_] = n.position_walk ** 2 * eye
        Q[2, P_, P_] = sa2 / 3.0 * eye
        Q[1, P_, V] = Q[1, V, P_] = sa2 / 2.0 * eye
        Q[0, TH, TH] = (sg2 + n.attitude_walk ** 2) * eye
        Q[0, V, V] = (sa2 + n.velocity_walk ** 2) * eye
        Q[0, BG, BG] = n.gyro_bias_walk ** 2 * eye
        Q[0, BA, BA] = n.accel_bias_walk ** 2 * eye
        self._q_basis = Q.reshape(3, N_ERR * N_ERR)
        self._dt_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def process_noise(self, dt: float) -> np.ndarray:
        """Discrete process noise (15, 15) of one step.

        The IMU white noise is isotropic, so in the world-frame error it is attitude
        independent: ``Q_θθ = σ_g² dt I``, ``Q_vv = σ_a² dt I``, ``Q_pv = σ_a² dt²/2 I``,
        ``Q_pp = σ_a² dt³/3 I``; bias random walks ``σ² dt``. Terms of order σ_bg² dt² are
        dropped (1e-9 of the kept ones).
        """
        return self._step(dt)[1]

    def _step(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(coefficients of Φ's varying entries (66,), Q (15, 15))`` of one step length,
        cached for the newest ``DT_CACHE_SIZE`` lengths (µs timestamps give a handful;
        a ``state_at`` between samples a new one)."""
        c = self._dt_cache.get(dt)
        if c is None:
            if len(self._dt_cache) >= DT_CACHE_SIZE:
                del self._dt_cache[next(iter(self._dt_cache))]
            h2, h3 = -0.5 * dt * dt, dt * dt * dt / 6.0
            coef = np.repeat([h2, h3, h2, -dt, -dt, -h2, -dt, dt], [9, 9, 9, 9, 9, 9, 9, 3])
            Q = np.dot((dt, dt * dt, dt * dt * dt), self._q_basis).reshape(N_ERR, N_ERR)
            c = self._dt_cache[dt] = (coef, Q)
        return c

    def transition(self, R: list, a_w: tuple, dt: float) -> np.ndarray:
        """Error-state transition Φ (15, 15) about rotation ``R`` (flat row-major list) and
        world force ``a_w`` (see :func:`_transition_index`): its 66 varying entries, the
        products of ``[R, A, A R]`` with powers of dt, written into an identity at once."""
        ax, ay, az = a_w
        # A R with A = [a]x, row by row: (a x column j of R) components.
        src = np.array(R + [
            0.0, -az, ay, az, 0.0, -ax, -ay, ax, 0.0,
            ay * R[6] - az * R[3], ay * R[7] - az * R[4], ay * R[8] - az * R[5],
            az * R[0] - ax * R[6], az * R[1] - ax * R[7], az * R[2] - ax * R[8],
            ax * R[3] - ay * R[0], ax * R[4] - ay * R[1], ax * R[5] - ay * R[2],
            1.0,
        ])
        phi = _EYE.copy()
        phi.put(_PHI_INDEX, src[_PHI_SOURCE] * self._step(dt)[0])
        return phi

    def predict(self, x: State, P: np.ndarray, d: Delta) -> tuple[State, np.ndarray]:
        """One filter interval: nominal mean and ``P1 = Φ P Φᵀ + Q(T)`` (a new array)."""
        x1, R, a_w = predict_mean(x, d)
        T = d[10]
        phi = self.transition(R, a_w, T)
        P1 = np.dot(np.dot(phi, P), phi.T)
        Q = self._step(T)[1]
        P1 += Q if self.q_scale == 1.0 else self.q_scale * Q
        return x1, P1

    @staticmethod
    def nis(P: np.ndarray, inn: Innovation) -> tuple[float, np.ndarray, np.ndarray]:
        """Normalised innovation squared ``rᵀ S⁻¹ r`` with ``S = H P Hᵀ + R``; also
        returns ``P Hᵀ`` (15, m) and ``S⁻¹`` for the update."""
        PHt = P @ inn.H.T
        inn.S = inn.H @ PHt + inn.R
        S_inv = inverse_spd(inn.S)
        r = inn.residual
        inn.nis = float(r @ S_inv @ r)
        return inn.nis, PHt, S_inv

    def correct(self, x: State, P: np.ndarray, inn: Innovation, gate: float | None = None,
                recover: bool = False) -> tuple[State, np.ndarray, bool, float]:
        """Gated measurement update; returns ``(x, P, accepted, nis)``.

        ``gate`` is the chi-square threshold on the NIS (None: ungated). ``recover`` first
        inflates P by ``δx₀ δx₀ᵀ``, ``δx₀ = W Hᵀ (H W Hᵀ)⁻¹ r`` the smallest correction of the
        directly measured states that explains the whole residual (``W = diag(P)``, zero
        for frozen states; without the correlations, so that e.g. a position jump is not
        read as a velocity error): after sustained rejection the filter admits it may be
        wrong by exactly that much, and the update then always passes (``H δx₀ = r``, so
        its NIS becomes a / (1 + a) < 1).

        The gain rows of ``inn.frozen`` are zeroed; the Joseph form keeps P the true
        covariance for that suboptimal gain. The correction is injected into the nominal
        state and P is reset for the new attitude linearisation point
        (``G_θ = I + [δθ/2]x`` for the world-frame error).
        """
        if recover:
            w = np.diag(P).copy()
            for i in inn.frozen:
                w[i] = 0.0
            WHt = w[:, None] * inn.H.T
            dx0 = WHt @ np.linalg.solve(inn.H @ WHt, inn.residual)
            P = P + np.outer(dx0, dx0)
        nis, PHt, S_inv = self.nis(P, inn)
        if gate is not None and nis > gate and not recover:
            return x, P, False, nis
        K = PHt @ S_inv
        for i in inn.frozen:
            K[i] = 0.0
        dx = K @ inn.residual
        x = inject(x, dx)
        # Joseph form with the reset folded in: P <- G [(I-KH) P (I-KH)ᵀ + K R Kᵀ] Gᵀ,
        # G = I + E where E = [δθ/2]x sits in the attitude rows only, so G A and G K are
        # row-block corrections of A and K.
        hx, hy, hz = (0.5 * dx[TH]).tolist()
        E = np.array([[0.0, -hz, hy], [hz, 0.0, -hx], [-hy, hx, 0.0]])
        A = _EYE - K @ inn.H
        A[TH] += E @ A[TH]
        K[TH] += E @ K[TH]
        P = A @ P @ A.T
        P += K @ inn.R @ K.T
        P += P.T
        P *= 0.5
        return x, P, True, nis


def inverse_spd(S: np.ndarray) -> np.ndarray:
    """Inverse of a small symmetric positive-definite matrix; closed form up to 3x3 (the
    innovation sizes here), where ``np.linalg.inv``'s call overhead would dominate."""
    m = S.shape[0]
    if m == 1:
        return 1.0 / S
    if m == 2:
        (a, b), (_, d) = S.tolist()
        return np.array([[d, -b], [-b, a]]) / (a * d - b * b)
    if m == 3:
        (a, b, c), (_, e, f), (_, _, i) = S.tolist()
        A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
        return np.array([[A, B, C], [B, a * i - c * c, b * c - a * f], [C, b * c - a * f, a * e - b * b]]) / (
            a * A + b * B + c * C)
    return np.linalg.inv(S)


def inject(x: State, dx: np.ndarray) -> State:
    """Nominal state corrected by an error-state vector (15,): ``q ← Exp(δθ) ⊗ q``."""
    d = dx.tolist()
    q = quat_mul(quat_exp(d[3], d[4], d[5]), x[6:10])
    n = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (
        x[0] + d[0], x[1] + d[1], x[2] + d[2],
        x[3] + d[6], x[4] + d[7], x[5] + d[8],
        q[0] * n, q[1] * n, q[2] * n, q[3] * n,
        x[10] + d[9], x[11] + d[10], x[12] + d[11],
        x[13] + d[12], x[14] + d[13], x[15] + d[14],
    )


def chi2_quantile(probability: float, dof: int) -> float:
    """Chi-square quantile (the gate threshold) by bisection on the regularised lower
    incomplete gamma function, evaluated by its power series (no scipy)."""
    s = 0.5 * dof

    def cdf(xv: float) -> float:
        z = 0.5 * xv
        term = math.exp(s * math.log(z) - z - math.lgamma(s + 1.0)) if z > 0 else 0.0
        total, k = term, 0
        while term > 1e-17 * total and k < 1000:
            k += 1
            term *= z / (s + k)
            total += term
        return total

    lo, hi = 0.0, 10.0 * dof + 100.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < probability else (lo, mid)
    return 0.5 * (lo + hi)


class InnovationGate:
    """Chi-square gate of one measurement kind, its counters and its recovery rule.

    A measurement passes when its NIS is below the ``probability`` quantile of the
    chi-square distribution with the residual's degrees of freedom. After
    ``recovery_count`` consecutive rejections, or rejections for ``recovery_time`` s, the
    next rejected one is fused with recovery (:meth:`ErrorStateEKF.correct` ``recover``):
    a persistent offset is a real change (a new RTK datum, a magnetic disturbance that
    stays), not a glitch, and the filter must follow it rather than diverge from it.
    """

    def __init__(self, probability: float, recovery_count: int, recovery_time: float):
        self.probability = probability
        self.recovery_count = recovery_count
        self.recovery_time = recovery_time
        self._thresholds: dict[int, float] = {}
        self.accepted = self.rejected = self.recovered = self.dropped = self.invalid = 0
        self.nis_sum = self.nis_norm_sum = 0.0
        self.nis_count = 0
        self.nis_last = float("nan")
        self._streak = 0
        self._streak_start = 0.0

    def threshold(self, dof: int) -> float:
        """NIS threshold for a ``dof``-dimensional residual."""
        thr = self._thresholds.get(dof)
        if thr is None:
            thr = self._thresholds[dof] = chi2_quantile(self.probability, dof)
        return thr

    def record_nis(self, nis: float, dof: int) -> None:
        self.nis_last = nis
        self.nis_sum += nis
        self.nis_norm_sum += nis / dof
        self.nis_count += 1

    def on_accept(self) -> None:
        self.accepted += 1
        self._streak = 0

    def on_reject(self, t: float) -> bool:
        """Count a rejection at time ``t``; True if recovery is due now."""
        self._streak += 1
        if self._streak == 1:
            self._streak_start = t
        if self._streak > self.recovery_count or t - self._streak_start >= self.recovery_time:
            self._streak = 0
            self.recovered += 1
            return True
        self.rejected += 1
        return False

    def stats(self) -> dict:
        """Counters and NIS statistics (``nis_mean_per_dof`` ≈ 1 for a consistent filter)."""
        n = max(self.nis_count, 1)
        return {
            "accepted": self.accepted, "rejected": self.rejected, "recovered": self.recovered,
            "dropped": self.dropped, "invalid": self.invalid,
            "nis_last": self.nis_last, "nis_mean": self.nis_sum / n if self.nis_count else float("nan"),
            "nis_mean_per_dof": self.nis_norm_sum / n if self.nis_count else float("nan"),
        }
