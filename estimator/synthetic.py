"""A small synthetic world for the estimator's tests and benchmark (not the simulator).

An analytic, smooth 3-D trajectory (a rest phase, then a Lissajous flight blended in by a
C³ ramp) with either a quadrotor attitude (body z along the specific force, heading
turning slowly) or an acrobatic one (a 180° roll and pitch through ±90°, independent of
the motion), and ideal sensors from it with the thesis' noise and rates (Tables 8-9):
IMU 400 Hz, RTK position 5 Hz, magnetometer every 0.44 s, FC attitude 50 Hz, each with its
own latency. Derivatives are 4th-order central differences of the analytic functions
(errors < 1e-6 of the signals), so the IMU is exact up to the added noise and biases.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import quaternion as quat
from .ekf import GRAVITY
from .measurements import AttitudeSample, FixQuality, GnssFix, ImuSample, MagSample


@dataclass(frozen=True)
class SyntheticSpec:
    """Trajectory and sensor parameters of one synthetic run (SI, radians)."""

    duration: float = 20.0
    rest: float = 1.0
    ramp: float = 2.0
    amplitude: tuple[float, float, float] = (10.0, 6.0, 1.5)
    frequency: tuple[float, float, float] = (1.2, 2.4, 1.7)
    attitude: str = "quadrotor"  # or "acrobatic"
    imu_rate: float = 400.0
    gnss_rate: float = 5.0
    mag_period: float = 0.44
    attitude_rate: float = 50.0
    gyro_sigma: float = math.radians(1.0)
    accel_sigma: float = 0.1
    gyro_bias_sigma: float = math.radians(0.3)
    accel_bias_sigma: float = 0.05
    gnss_sigma: float = 0.01
    gnss_velocity_sigma: float | None = None  # None: fixes carry no velocity
    attitude_sigma: float = math.radians(0.5)
    mag_sigma: float = 0.05
    inclination: float = math.radians(63.0)
    declination: float = math.radians(3.0)
    mag_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_matrix: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # raw = M m + offset
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gnss_latency: float = 0.0
    mag_latency: float = 0.0
    attitude_latency: float = 0.0
    gnss_outage: tuple[float, float] | None = None  # (start, end) validity times without fixes
    gnss_glitches: tuple[tuple[float, tuple[float, float, float]], ...] = ()  # (t, offset) on one fix
    gnss_offset_after: tuple[float, tuple[float, float, float]] | None = None  # lasting jump
    seed: int = 0


@dataclass
class SyntheticRun:
    """Truth at the IMU times (``t`` (n,), ``p``, ``v`` (n, 3), ``q`` (n, 4), biases (3,))
    and the measurement stream in arrival order: ``events`` of ``(arrival_t, sample)``."""

    spec: SyntheticSpec
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    events: list = field(default_factory=list)

    def earth_field(self) -> np.ndarray:
        s = self.spec
        ci = math.cos(s.inclination)
        return np.array([ci * math.sin(s.declination), ci * math.cos(s.declination), -math.sin(s.inclination)])


def _smooth(u: np.ndarray) -> np.ndarray:
    """C³ step from 0 to 1 on [0, 1] (7th-order smoothstep)."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 4 * (35 - 84 * u + 70 * u ** 2 - 20 * u ** 3)


def _position(spec: SyntheticSpec, t: np.ndarray) -> np.ndarray:
    tau = np.maximum(t - spec.rest, 0.0)
    s = _smooth(tau / spec.ramp)[..., None]
    amp, freq = np.array(spec.amplitude), np.array(spec.frequency)
    return np.array([0.0, 0.0, 1.0]) + s * amp * np.sin(freq * tau[..., None])


def _d1(f, t: np.ndarray, h: float) -> np.ndarray:
    return (f(t - 2 * h) - 8 * f(t - h) + 8 * f(t + h) - f(t + 2 * h)) / (12 * h)


def _d2(f, t: np.ndarray, h: float) -> np.ndarray:
    return (-f(t - 2 * h) + 16 * f(t - h) - 30 * f(t) + 16 * f(t + h) - f(t + 2 * h)) / (12 * h * h)


def _rotation(spec: SyntheticSpec, t: np.ndarray) -> np.ndarray:
    tau = np.maximum(t - spec.rest, 0.0)
    s = _smooth(tau / spec.ramp)
    if spec.attitude == "acrobatic":
        roll = math.pi * _smooth((tau - 3.0) / 2.0) + 0.3 * s * np.sin(0.9 * tau)
        pitch = 1.75 * s * np.sin(0.5 * tau)  # peaks at ±100°: through ±90° twice per cycle
        yaw = s * (0.4 * tau + 0.5 * np.sin(0.7 * tau))
        return quat.to_matrix(quat.multiply(quat.multiply(
            quat.exp(np.stack([0 * yaw, 0 * yaw, yaw], -1)), quat.exp(np.stack([0 * pitch, pitch, 0 * pitch], -1))),
            quat.exp(np.stack([roll, 0 * roll, 0 * roll], -1))))
    thrust = _d2(lambda tt: _position(spec, tt), t, 2e-3) + np.array([0.0, 0.0, GRAVITY])
    z = thrust / np.linalg.norm(thrust, axis=-1, keepdims=True)
    yaw = s * (0.3 * tau + 0.5 * np.sin(0.7 * tau))
    heading = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], -1)
    y = np.cross(z, heading)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([np.cross(y, z), y, z], axis=-1)


def generate(spec: SyntheticSpec = SyntheticSpec()) -> SyntheticRun:
    """Truth and sensor stream of one run."""
    rng = np.random.default_rng(spec.seed)
    n = int(round(spec.duration * spec.imu_rate)) + 1
    t = np.arange(n) / spec.imu_rate
    pos = lambda tt: _position(spec, tt)  # noqa: E731
    rot = lambda tt: _rotation(spec, tt)  # noqa: E731
    p, v, a = pos(t), _d1(pos, t, 1e-3), _d2(pos, t, 2e-3)
    R = rot(t)
    Rdot = _d1(rot, t, 1e-4)
    W = np.einsum("nji,njk->nik", R, Rdot)  # Rᵀ Ṙ = [ω]x
    omega = 0.5 * np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1)
    q = quat.from_matrix(R)
    bg = rng.normal(0.0, spec.gyro_bias_sigma, 3)
    ba = rng.normal(0.0, spec.accel_bias_sigma, 3)
    force = np.einsum("nji,nj->ni", R, a + np.array([0.0, 0.0, GRAVITY]))
    gyro = omega + bg + rng.normal(0.0, spec.gyro_sigma, (n, 3))
    accel = force + ba + rng.normal(0.0, spec.accel_sigma, (n, 3))
    run = SyntheticRun(spec, t, p, v, q, bg, ba)
    events: list[tuple[float, int, object]] = [(t[i], 0, ImuSample(t[i], gyro[i], accel[i])) for i in range(n)]

    lever = np.array(spec.lever_arm)
    step = int(round(spec.imu_rate / spec.gnss_rate))
    for i in range(step, n, step):
        if spec.gnss_outage and spec.gnss_outage[0] <= t[i] < spec.gnss_outage[1]:
            continue
        z = p[i] + R[i] @ lever + rng.normal(0.0, spec.gnss_sigma, 3)
        for tg, off in spec.gnss_glitches:
            if abs(t[i] - tg) < 0.5 / spec.gnss_rate:
                z = z + np.array(off)
        if spec.gnss_offset_after and t[i] >= spec.gnss_offset_after[0]:
            z = z + np.array(spec.gnss_offset_after[1])
        vel = None
        if spec.gnss_velocity_sigma is not None:
            vel = (v[i] + R[i] @ np.cross(omega[i], lever))[:2] + rng.normal(0.0, spec.gnss_velocity_sigma, 2)
        fix = GnssFix(t[i], z, np.full(3, spec.gnss_sigma), FixQuality.RTK_FIXED, velocity=vel,
                      velocity_sigma=spec.gnss_velocity_sigma)
        events.append((t[i] + spec.gnss_latency, 1, fix))

    m_earth = run.earth_field()
    M, b = np.array(spec.mag_matrix), np.array(spec.mag_offset)
    for tm in np.arange(spec.mag_period, spec.duration, spec.mag_period):
        i = int(round(tm * spec.imu_rate))
        field_b = R[i].T @ m_earth + rng.normal(0.0, spec.mag_sigma, 3)
        events.append((t[i] + spec.mag_latency, 2, MagSample(t[i], M @ field_b + b)))

    step = int(round(spec.imu_rate / spec.attitude_rate))
    for i in range(step, n, step):
        q_fc = quat.multiply(q[i], quat.exp(rng.normal(0.0, spec.attitude_sigma, 3)))
        events.append((t[i] + spec.attitude_latency, 3, AttitudeSample(t[i], q_fc)))

    events.sort(key=lambda e: (e[0], e[1]))
    run.events = [(e[0], e[2]) for e in events]
    return run


@dataclass
class RunErrors:
    """Estimation errors at the recorded IMU samples after alignment: ``t`` (k,),
    ``position`` (k, 3) m, ``euler`` (k, 3) wrapped roll/pitch/yaw error rad, ``attitude``
    (k, 3) world-frame rotation error rad, ``velocity`` (k, 3), ``nees`` (k,) of
    ``[δp, δθ, δv]`` (9 dof), ``sigma`` (k, 15) filter 1-σ."""

    t: np.ndarray
    position: np.ndarray
    euler: np.ndarray
    attitude: np.ndarray
    velocity: np.ndarray
    nees: np.ndarray
    sigma: np.ndarray

    def summary(self, after: float = 0.0) -> dict:
        """Thesis-style totals (RMS over the three components) after time ``after``."""
        k = self.t >= after
        rms = lambda e: float(np.sqrt(np.mean(e[k] ** 2)))  # noqa: E731
        return {
            "position_rmse_m": rms(self.position),
            "position_xyz_rmse_m": [rms(self.position[:, i]) for i in range(3)],
            "attitude_rmse_deg": math.degrees(rms(self.euler)),
            "roll_pitch_yaw_rmse_deg": [math.degrees(rms(self.euler[:, i])) for i in range(3)],
            "attitude_geodesic_rmse_deg": math.degrees(float(np.sqrt(np.mean(np.sum(self.attitude[k] ** 2, 1))))),
            "heading_rmse_deg": math.degrees(rms(self.attitude[:, 2])),
            "velocity_rmse_m_s": rms(self.velocity),
            "nees_mean": float(np.mean(self.nees[k])),
        }


def evaluate(estimator, run: SyntheticRun, record_every: int = 4) -> RunErrors:
    """Feed the whole run and compare ``estimator.state()`` with the truth at every
    ``record_every``-th IMU sample (after the samples arriving at that instant)."""
    rows = []
    index = {float(ti): i for i, ti in enumerate(run.t)}
    events = run.events
    for j, (arrival, sample) in enumerate(events):
        estimator.add(sample)
        nxt = events[j + 1][0] if j + 1 < len(events) else math.inf
        i = index.get(float(arrival))
        if i is not None and i % record_every == 0 and nxt > arrival:
            s = estimator.state()
            if s is not None and abs(s.t - run.t[i]) < 1e-9:
                rows.append((i, s))
    idx = np.array([i for i, _ in rows])
    p = np.array([s.p for _, s in rows])
    v = np.array([s.v for _, s in rows])
    q = np.array([s.q for _, s in rows])
    P = np.array([s.covariance for _, s in rows])
    dth = quat.log(quat.multiply(run.q[idx], quat.conjugate(q)))  # q_true = Exp(δθ) ⊗ q
    dp, dv = run.p[idx] - p, run.v[idx] - v
    euler = quat.wrap_angle(quat.to_euler(run.q[idx]) - quat.to_euler(q))
    e9 = np.concatenate([dp, dth, dv], axis=1)
    nees = np.einsum("ni,nij,nj->n", e9, np.linalg.inv(P[:, :9, :9]), e9)
    return RunErrors(run.t[idx], dp, euler, dth, dv, nees, np.sqrt(np.einsum("nii->ni", P)))


def benchmark(seconds: float = 20.0, delay: float = 0.4, config=None, query_rate: float = 100.0) -> dict:
    """Wall-clock cost of the estimator on a synthetic race-like run: 400 Hz IMU, 5 Hz RTK
    with velocity delayed by ``delay`` s, magnetometer every 0.44 s, FC attitude at 50 Hz
    (fused at the configured 25 Hz), and a ``state_at`` at ``query_rate`` as the control
    loop makes. ``config``: the estimator's (its latencies replaced), default
    ``EstimatorConfig()``.

    Returns ``ekf_realtime_factor`` (simulated s per wall s, everything included;
    ``ekf_cpu_realtime_factor`` per s of the thread's CPU time, less inflated on a loaded
    machine),
    ``ekf_us_per_imu`` (one IMU sample), ``ekf_us_per_delayed_update`` (one delayed fix with
    velocity: its fusion plus the replay it causes — which the next ``state_at`` runs — less
    that query's median cost without a replay) and ``ekf_us_per_query`` (that median);
    and, independent of the machine's load, ``ekf_delayed_fixes``, ``ekf_velocity_updates``
    (fixes whose velocity was fused; below 1 m/s it is not) and ``ekf_replayed_nodes_per_fix``
    (per fix inside the history: those valid before the alignment are dropped).
    """
    import dataclasses

    from .facade import Estimator, EstimatorConfig

    spec = SyntheticSpec(duration=seconds, gnss_latency=delay, gnss_velocity_sigma=0.05)
    run = generate(spec)
    config = dataclasses.replace(config or EstimatorConfig(), gnss_latency_s=delay, mag_latency_s=0.0,
                                 attitude_latency_s=0.0)
    est = Estimator(config)
    samples = [s for _, s in run.events]
    j = 0
    while not est.aligned:  # alignment (collecting rest data) is not what is measured
        est.add(samples[j])
        j += 1
    t_start = est.state().t
    clock = time.perf_counter
    imu_cost, imu_count = 0.0, 0
    fix_cost: list[float] = []  # each delayed fix: its add_gnss and the next query
    query_cost: list[float] = []  # queries without a fix before them
    after_fix = False
    next_query = t_start
    wall0, cpu0 = clock(), time.thread_time()
    for s in samples[j:]:
        c0 = clock()
        est.add(s)
        c1 = clock()
        if isinstance(s, ImuSample):
            imu_cost += c1 - c0
            imu_count += 1
            if s.t >= next_query:
                next_query += 1.0 / query_rate
                est.state_at(s.t)
                c2 = clock()
                if after_fix:
                    fix_cost[-1] += c2 - c1
                else:
                    query_cost.append(c2 - c1)
                after_fix = False
        elif isinstance(s, GnssFix):
            fix_cost.append(c1 - c0)
            after_fix = True
    wall, cpu = clock() - wall0, time.thread_time() - cpu0
    query = float(np.median(query_cost)) if query_cost else 0.0
    health = est.health()
    return {
        "ekf_realtime_factor": (run.t[-1] - t_start) / wall,
        "ekf_cpu_realtime_factor": (run.t[-1] - t_start) / cpu,
        "ekf_us_per_imu": imu_cost / max(imu_count, 1) * 1e6,
        "ekf_us_per_delayed_update": (float(np.mean(fix_cost)) - query) * 1e6 if fix_cost else float("nan"),
        "ekf_us_per_query": query * 1e6,
        "ekf_filter_rate_hz": config.filter_rate_hz,
        "ekf_delayed_fixes": len(fix_cost),
        "ekf_velocity_updates": health["gnss_velocity"]["accepted"],
        "ekf_replayed_nodes_per_fix": health["replayed_steps"] / max(len(fix_cost) - health["gnss"]["dropped"], 1),
    }
