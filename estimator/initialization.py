"""In-motion initialisation: position, velocity and the full attitude from a short window of
GNSS fixes and the IMU, with no call from the user and no need to stand still.

Over a window of fixes the gyro gives the body's rotation relative to the window's start,
``ΔR(t)``, and with it the specific force integrated in the start's body frame,
``α(t) = ∫∫ ΔR f dτ ds``. The antenna then follows exactly::

    z(t) = p₀ + v₀ τ + ½ g τ² + R₀ (α(t) + ΔR(t) l),     τ = t - t₀

with unknowns ``p₀, v₀`` (linear) and the start attitude ``R₀``; a receiver velocity
(RMC/VTG), where a fix has one, adds ``v(t) = v₀ + g τ + R₀ β(t)`` (``β = ∫ ΔR f``).
Gravity makes the tilt of ``R₀`` observable at once; the heading becomes observable as soon as the vehicle
accelerates horizontally (the horizontal specific force must point where the GNSS track
bends). A Gauss-Newton fit from a bank of heading hypotheses (the cost is not convex in
heading) finds ``R₀``; its covariance says whether the heading is determined yet, and a
second minimum about as good as the best means it is not. Magnetometer samples in the
window, when present, enter the same fit as heading residuals (the model of
:mod:`.fusion.mag`), so a calibrated magnetometer initialises heading without
acceleration.

The residual covariance holds the fixes' σ and the configured accelerometer white noise
doubly integrated over τ (``q² τ³ / 3``); the fitted covariance is then scaled by the fit's
own reduced χ² (up when the data are rougher than that model, as on a vibrating IMU; down
at most 10x, and only with enough degrees of freedom), so the start is as wide as the data
say. The filter starts at the window's first IMU sample and re-propagates the buffered IMU
to now, so the history covers the window for late measurements.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import quaternion as quat
from .ekf import GRAVITY, N_ERR, P_, TH, V, NoiseParams, State, quat_exp, quat_mul
from .alignment import up_to_world
from .fusion import gnss
from .fusion.mag import heading_residual
from .magcal import MagCalibration
from .measurements import GnssFix

_G = np.array([0.0, 0.0, -GRAVITY])


@dataclass(frozen=True)
class MotionAlignmentConfig:
    """When the in-motion fit is trusted.

    ``min_fixes`` / ``min_span_s``: the least window; ``max_span_s``: the longest (the gyro
    bias is unknown during the fit, so the attitude it carries drifts with the span);
    ``max_heading_sigma_rad``: the fitted heading's 1-σ at most; ``hypotheses``: start
    headings of the bank; ``ambiguity_chi2``: a second minimum more than 20° away must cost
    at least this much more; ``max_reduced_chi2``: the fit's roughness beyond which the
    window is not explained by rigid motion (a glitch, a wrong clock) and waits;
    ``mag_samples``: magnetometer samples used at most; ``min_dof_to_shrink``: degrees of
    freedom from which the fit's variance factor may also shrink its covariance.
    """

    min_fixes: int = field(default=4, metadata={"range": (3, 100)})
    min_span_s: float = field(default=0.6, metadata={"range": (0.05, 30.0)})
    max_span_s: float = field(default=2.0, metadata={"range": (0.1, 60.0)})
    max_heading_sigma_rad: float = field(default=math.radians(3.0), metadata={"range": (1e-4, 1.0)})
    hypotheses: int = field(default=8, metadata={"range": (1, 72)})
    ambiguity_chi2: float = field(default=9.0, metadata={"range": (0.0, 1e6)})
    max_reduced_chi2: float = field(default=25.0, metadata={"range": (1.0, 1e6)})
    mag_samples: int = field(default=10, metadata={"range": (0, 1000)})
    min_dof_to_shrink: int = field(default=9, metadata={"range": (1, 10000)})
    # Floors added to the fitted covariance for what the fit does not model (the unknown
    # gyro bias over the window, the IMU's own scale errors).
    sigma_tilt_floor_rad: float = field(default=math.radians(1.0), metadata={"range": (0.0, 1.0)})
    sigma_heading_floor_rad: float = field(default=math.radians(1.0), metadata={"range": (0.0, 1.0)})
    sigma_velocity_floor: float = field(default=0.05, metadata={"range": (0.0, 10.0)})


@dataclass(frozen=True)
class Solution:
    """A fit: ``t`` (the window start, an IMU sample time), nominal state ``x`` and error
    covariance ``P`` there, its heading σ and reduced χ², and the newest fix it used."""

    t: float
    t_last_fix: float
    x: State
    P: np.ndarray
    heading_sigma: float
    reduced_chi2: float


class Kinematics:
    """The IMU integrated from a start sample: per sample ``ΔR`` (n, 3, 3), ``β`` and ``α``
    (n, 3) (the single and double integrals of the rotated specific force) and times (n,)."""

    def __init__(self, t: np.ndarray, imu: np.ndarray):
        n = len(t)
        dR = np.empty((n, 3, 3))
        beta = np.zeros((n, 3))
        alpha = np.zeros((n, 3))
        q = (1.0, 0.0, 0.0, 0.0)
        dR[0] = np.eye(3)
        # The same trapezoidal step as the filter's propagation (ekf.predict_mean).
        for k in range(1, n):
            dt = t[k] - t[k - 1]
            w = 0.5 * (imu[k - 1, :3] + imu[k, :3]) * (0.5 * dt)
            dq = quat_exp(*w.tolist())
            q_mid = quat_mul(q, dq)
            q = quat_mul(q_mid, dq)
            f = quat.to_matrix(np.array(q_mid)) @ (0.5 * (imu[k - 1, 3:] + imu[k, 3:]))
            beta[k] = beta[k - 1] + f * dt
            alpha[k] = alpha[k - 1] + beta[k - 1] * dt + f * (0.5 * dt * dt)
            dR[k] = quat.to_matrix(np.array(q))
        self.t, self.dR, self.alpha, self.beta, self.omega = t, dR, alpha, beta, imu[:, :3]

    def at(self, tq: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(ΔR, α, β, ω)`` at time ``tq``: α and β linearly between samples (a 120 Hz IMU
        moves less than a millimetre of α in between), ΔR and the body rate ω of the
        nearer sample."""
        k = int(np.clip(np.searchsorted(self.t, tq) - 1, 0, len(self.t) - 2))
        f = (tq - self.t[k]) / (self.t[k + 1] - self.t[k])
        n = k if f < 0.5 else k + 1
        return (self.dR[n], self.alpha[k] + f * (self.alpha[k + 1] - self.alpha[k]),
                self.beta[k] + f * (self.beta[k + 1] - self.beta[k]), self.omega[n])


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return quat.normalize(quat.from_matrix(u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt))


def fit(kin: Kinematics, fixes: list[tuple], lever_arm: np.ndarray, accel_noise: float, velocity_sigma: float,
        mags: list[tuple[float, np.ndarray]], mag_sigma: float, declination: float,
        config: MotionAlignmentConfig) -> tuple[Solution | None, str]:
    """Fit ``(p₀, v₀, R₀)`` at ``kin.t[0]`` to ``fixes`` ``(t, antenna ENU, σ[, GnssFix])``
    (the fix's velocity used where it has one, σ at least ``velocity_sigma``) and the unit
    body fields ``mags`` ``(t, m)``; returns the solution, or None and the reason it is not
    trusted yet."""
    t0 = kin.t[0]
    tau = np.array([f[0] - t0 for f in fixes])
    sig2 = np.array([f[2] for f in fixes]) ** 2 + (accel_noise ** 2 * tau ** 3 / 3.0)[:, None]
    geo = [kin.at(f[0]) for f in fixes]
    # Receiver velocities (RMC/VTG) where the fixes carry them: the antenna's horizontal
    # velocity v₀ + g τ + R₀ (β + ΔR (ω x l)).
    vel = [(k, f[3].velocity, max(f[3].velocity_sigma or 0.0, velocity_sigma)) for k, f in enumerate(fixes)
           if len(f) > 3 and f[3].velocity is not None and np.all(np.isfinite(f[3].velocity))]
    problem = _Problem(
        tau=tau,
        known=np.array([f[1] for f in fixes]) - 0.5 * _G * (tau ** 2)[:, None],
        a=np.array([al + dR @ lever_arm for dR, al, _, _ in geo]),
        w=1.0 / sig2.reshape(-1),
        vel_tau=np.array([tau[k] for k, _, _ in vel]),
        vel_known=np.array([np.asarray(v, dtype=float) - (_G * tau[k])[:2] for k, v, _ in vel]).reshape(-1, 2),
        vel_b=np.array([geo[k][2] + geo[k][0] @ np.cross(geo[k][3], lever_arm) for k, _, _ in vel]).reshape(-1, 3),
        vel_w=np.repeat([1.0 / (s * s + accel_noise ** 2 * tau[k]) for k, _, s in vel], 2),
        mag_dirs=[kin.at(tm)[0] @ m for tm, m in mags],
        mag_sigma=mag_sigma, declination=declination)
    # Tilt guess: the window's mean specific force, in the start frame, points up.
    tilt = up_to_world(kin.beta[-1] if np.any(kin.beta[-1]) else np.array([0.0, 0.0, 1.0]))
    results = sorted((problem.solve(quat.to_matrix(quat.multiply(
        quat.exp(np.array([0.0, 0.0, 2.0 * math.pi * k / config.hypotheses])), tilt)))
        for k in range(config.hypotheses)), key=lambda r: r[0])
    cost, R0, lin, info = results[0]
    dof = len(problem.w) + len(problem.vel_w) + len(problem.mag_dirs) - 9
    red = cost / max(1, dof)
    if red > config.max_reduced_chi2:
        return None, f"fixes not explained by the IMU's motion (reduced chi2 {red:.1f})"
    # The variance factor of the fit scales its covariance: the white-noise model of the
    # accelerometer is pessimistic for vibration (high-frequency, it hardly integrates into
    # position) and optimistic for slow errors. With few degrees of freedom the factor is
    # itself too uncertain to shrink the covariance, and it never shrinks it more than 10x.
    # A tiny prior keeps the inverse finite where the data say nothing (a heading without
    # acceleration): there its σ comes out huge, as it should, not zero as a pseudo-inverse
    # would make it.
    cov = np.linalg.inv(info + 1e-9 * np.trace(info) / 9.0 * np.eye(9))
    cov *= max(red, 0.1) if dof >= config.min_dof_to_shrink else max(1.0, red)
    heading_sigma = math.sqrt(max(float(cov[8, 8]), 0.0))
    if heading_sigma > config.max_heading_sigma_rad:
        return None, (f"heading not observable yet (sigma {math.degrees(heading_sigma):.1f} deg): "
                      "needs horizontal acceleration or a calibrated magnetometer")
    yaw0 = float(quat.yaw_of(quat.from_matrix(R0)))
    for c, R1, _, _ in results[1:]:
        yaw1 = float(quat.yaw_of(quat.from_matrix(R1)))
        if abs(quat.wrap_angle(yaw1 - yaw0)) > math.radians(20.0):
            if (c - cost) / max(1.0, red) < config.ambiguity_chi2:
                return None, f"heading ambiguous ({math.degrees(yaw0):.0f} or {math.degrees(yaw1):.0f} deg)"
            break
    x = tuple(np.concatenate([lin[:3], lin[3:], _rot_to_quat(R0), np.zeros(6)]).tolist())
    P = np.zeros((N_ERR, N_ERR))
    # The fit's unknowns are ordered (p₀, v₀, δθ): onto the error state's [δp, δθ, δv].
    order = np.r_[np.arange(P_.start, P_.stop), np.arange(V.start, V.stop), np.arange(TH.start, TH.stop)]
    P[np.ix_(order, order)] = cov
    P[TH, TH] += np.diag([config.sigma_tilt_floor_rad ** 2] * 2 + [config.sigma_heading_floor_rad ** 2])
    P[V, V] += config.sigma_velocity_floor ** 2 * np.eye(3)
    return Solution(float(t0), float(tau[-1] + t0), x, P, heading_sigma, red), "ok"


@dataclass
class _Problem:
    """The weighted least-squares problem of :func:`fit`: ``tau`` (m,), ``known`` (m, 3) the
    fixes minus gravity's part, ``a`` (m, 3) ``α + ΔR l`` in the start frame, ``w`` (3m,)
    weights; velocities: ``vel_tau`` (k,), ``vel_known`` (k, 2) minus gravity's part,
    ``vel_b`` (k, 3) ``β + ΔR (ω x l)``, ``vel_w`` (2k,); ``mag_dirs`` unit fields rotated
    into the start frame."""

    tau: np.ndarray
    known: np.ndarray
    a: np.ndarray
    w: np.ndarray
    vel_tau: np.ndarray
    vel_known: np.ndarray
    vel_b: np.ndarray
    vel_w: np.ndarray
    mag_dirs: list
    mag_sigma: float
    declination: float

    def linearise(self, R0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(residual, J, weights, (p₀, v₀))`` about ``R₀``, with ``p₀, v₀`` eliminated by
        their weighted least squares for this ``R₀`` (they enter linearly)."""
        m, k = len(self.tau), len(self.vel_tau)
        J = np.zeros((3 * m + 2 * k, 9))
        J[:3 * m, 0:3] = np.tile(np.eye(3), (m, 1))
        J[:3 * m, 3:6] = (self.tau[:, None, None] * np.eye(3)).reshape(3 * m, 3)
        J[3 * m:, 3:5] = np.tile(np.eye(2), (k, 1))
        ra, rb = self.a @ R0.T, self.vel_b @ R0.T
        r = np.concatenate([(self.known - ra).reshape(-1), (self.vel_known - rb[:, :2]).reshape(-1)])
        w = np.concatenate([self.w, self.vel_w])
        JW = J[:, :6] * w[:, None]
        lin = np.linalg.solve(JW.T @ J[:, :6], JW.T @ r)
        r = r - J[:, :6] @ lin
        J[:3 * m, 6:9] = -quat.skew(ra).reshape(3 * m, 3)
        J[3 * m:, 6:9] = -quat.skew(rb)[:, :2].reshape(2 * k, 3)
        rows, res, wts = [J], [r], [w]
        for d in self.mag_dirs:
            mw = R0 @ d
            rm, h = heading_residual(mw, self.declination)
            if h is not None:
                row = np.zeros((1, 9))
                row[0, 6:9] = h
                rows.append(row)
                res.append(np.array([rm]))
                wts.append(np.array([(mw[0] ** 2 + mw[1] ** 2) / self.mag_sigma ** 2]))
        return np.concatenate(res), np.vstack(rows), np.concatenate(wts), lin

    def solve(self, R0: np.ndarray, iterations: int = 10) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Gauss-Newton on ``δθ`` from ``R₀``; returns ``(cost, R₀, (p₀, v₀), information)``."""
        for _ in range(iterations + 1):
            r, J, w, lin = self.linearise(R0)
            JW = J * w[:, None]
            info = JW.T @ J
            step = np.linalg.lstsq(info, JW.T @ r, rcond=1e-12)[0]
            if _ == iterations or np.linalg.norm(step[6:9]) < 1e-8:
                break
            R0 = quat.to_matrix(quat.exp(step[6:9])) @ R0
        return float(r @ (w * r)), R0, lin, info


class MotionAligner:
    """Collects IMU samples, fixes and calibrated magnetometer directions over a sliding
    window and fits the start state whenever a new fix is covered by the IMU stream.
    ``status`` says what it waits for."""

    def __init__(self, config: MotionAlignmentConfig, noise: NoiseParams, lever_arm: np.ndarray,
                 calibration: MagCalibration, declination: float, use_mag: bool, max_latency_s: float):
        self.config, self.noise = config, noise
        self.lever_arm, self.calibration, self.declination = lever_arm, calibration, declination
        # An uncalibrated field has unknown offsets; its direction is no heading.
        self.use_mag = use_mag and calibration.fitted
        self._keep_s = config.max_span_s + max_latency_s + 0.5
        self._imu_t: list[float] = []
        self._imu: list[np.ndarray] = []
        self._fixes: list[tuple[float, np.ndarray, np.ndarray, GnssFix]] = []
        self._mags: list[tuple[float, np.ndarray]] = []
        self._tried = -math.inf
        self.status = "waiting for GNSS fixes"

    def add_imu(self, t: float, gyro: np.ndarray, accel: np.ndarray) -> None:
        if self._imu_t and not t > self._imu_t[-1]:
            return
        self._imu_t.append(t)
        self._imu.append(np.concatenate([gyro, accel]))
        oldest = min(t - self._keep_s, self._fixes[0][0] if self._fixes else t)
        while len(self._imu_t) > 2 and self._imu_t[1] <= oldest:
            del self._imu_t[0], self._imu[0]

    def add_fix(self, fix: GnssFix) -> None:
        s = gnss.sigma(fix, self.noise)
        if s is None or not np.all(np.isfinite(fix.position)):
            return
        self._fixes.append((float(fix.t), np.asarray(fix.position, dtype=float), s, fix))
        self._fixes.sort(key=lambda f: f[0])
        newest = self._fixes[-1][0]
        self._fixes = [f for f in self._fixes if f[0] >= newest - self.config.max_span_s]

    def add_mag(self, t: float, field_raw: np.ndarray) -> None:
        if not self.use_mag:
            return
        m = self.calibration.apply(np.asarray(field_raw, dtype=float))
        n = float(np.linalg.norm(m))
        if math.isfinite(n) and n > 0.0:
            self._mags.append((t, m / n))
            self._mags = [s for s in self._mags if s[0] >= t - self.config.max_span_s]

    def fixes_after(self, t: float) -> list[GnssFix]:
        """Buffered fixes valid after ``t``, in order."""
        return [f[3] for f in self._fixes if f[0] > t]

    def imu_from(self, t: float) -> list[tuple[float, tuple]]:
        """Buffered IMU samples ``(t, 6-tuple)`` at or after ``t``, in order."""
        return [(ti, tuple(u.tolist())) for ti, u in zip(self._imu_t, self._imu) if ti >= t]

    def solve(self) -> Solution | None:
        """A fit when a fix newly covered by the IMU came in and the window allows one."""
        if len(self._imu_t) < 2:
            return None
        c = self.config
        t_imu = np.array(self._imu_t)
        # Only fixes the IMU has reached: a fix ahead of the stream waits for it.
        fixes = [f for f in self._fixes if t_imu[0] <= f[0] <= t_imu[-1]]
        if not fixes or fixes[-1][0] <= self._tried:
            return None
        self._tried = fixes[-1][0]
        if len(fixes) < c.min_fixes or fixes[-1][0] - fixes[0][0] < c.min_span_s:
            self.status = (f"waiting for fixes covered by the IMU: {len(fixes)} of {c.min_fixes} over "
                           f"{(fixes[-1][0] - fixes[0][0]) if fixes else 0.0:.2f} of {c.min_span_s} s")
            return None
        k0 = max(0, int(np.searchsorted(t_imu, fixes[0][0], side="right")) - 1)
        kin = Kinematics(t_imu[k0:], np.array(self._imu[k0:]))
        mags = [m for m in self._mags if kin.t[0] <= m[0] <= kin.t[-1]]
        if len(mags) > c.mag_samples:
            mags = [mags[i] for i in np.linspace(0, len(mags) - 1, c.mag_samples).astype(int)]
        sol, reason = fit(kin, fixes, self.lever_arm, self.noise.accel_noise, self.noise.gnss_velocity_sigma,
                          mags, self.noise.mag_sigma, self.declination, c)
        self.status = "solved" if sol is not None else reason
        return sol
