"""MPC, reference sampler and disturbance observer: behaviour on the MPC's own model, flown
through the Pilot (which owns the sampler, the observer and the fallback) as in flight."""
from __future__ import annotations

import numpy as np
import pytest

from estimator import NavState
from estimator import quaternion as quat
from offboard.disturbance import DisturbanceConfig, DisturbanceEstimator
from offboard import Pilot, PilotConfig, ThrustModel
from offboard.model import VehicleParams
from offboard.mpc import NOMINAL_DISTURBANCE, MpcConfig, MpcController
from offboard.sampler import ReferenceSampler
from offboard.trajectory import FlatOutputs, Trajectory

PARAMS = VehicleParams()


class Circle(Trajectory):
    """Horizontal circle of ``radius`` at ``speed``, yaw fixed or following the velocity;
    ``radius=0`` is hover at the centre."""

    name = "test_circle"

    def __init__(self, radius: float, speed: float, duration: float, yaw_follow: bool = False):
        self.r = radius
        self.w = speed / radius if radius > 0 else 0.0
        self._duration = duration
        self.yaw_follow = yaw_follow

    @property
    def duration(self) -> float:
        return self._duration

    def flat(self, t: np.ndarray) -> FlatOutputs:
        r, w = self.r, self.w
        c, s, o = np.cos(w * t), np.sin(w * t), np.zeros_like(t)
        circ = lambda k, a, b: np.stack([r * w**k * a, r * w**k * b, o], -1)  # noqa: E731
        p = circ(0, c, s) + np.array([0.0, 0.0, 1.0])
        yaw = (w * t + np.pi / 2) if self.yaw_follow else o
        yaw_rate = (o + w) if self.yaw_follow else o
        return FlatOutputs(t, p, circ(1, -s, c), circ(2, -c, -s), circ(3, s, -c), circ(4, c, s), yaw, yaw_rate, o)


def fly(controller, trajectory, seconds, x0, d_true=NOMINAL_DISTURBANCE, period=0.01, plant=None):
    """Closed loop through a Pilot on the MPC model (or ``plant``, a model step function)
    with the true parameter ``d_true``; returns the position errors (m), the Pilot's
    commands and the Pilot."""
    plant = controller.step if plant is None else plant
    # No solve budget: the result must not depend on the machine's load.
    pilot = Pilot(controller, PARAMS, ThrustModel(thrust_max=PARAMS.thrust_max), config=PilotConfig(solve_budget_ms=None))
    x = np.asarray(x0, dtype=float)
    errors, commands = [], []
    for i in range(int(round(seconds / period))):
        t = i * period
        omega = x[10:13].copy() if len(x) > 10 else np.zeros(3)
        cmd = pilot.command(t, t, NavState(t=t, p=x[:3].copy(), v=x[3:6].copy(), q=x[6:10].copy(), omega=omega), trajectory)
        commands.append(cmd)
        flown = pilot.thrust_model.thrust(cmd.thrust_normalized) / PARAMS.mass
        x = np.asarray(plant(x, np.concatenate([[flown], cmd.body_rates]), d_true, period)).ravel()
        x[6:10] = quat.normalize(x[6:10])
        errors.append(np.linalg.norm(x[:3] - trajectory.sample(t + period).p[0]))
        assert np.all(np.isfinite(x))
    return np.asarray(errors), commands, pilot


def on_reference(sampler, t):
    ref = sampler.window(t)
    return np.concatenate([ref.p[0], ref.v[0], ref.q[0]])


@pytest.fixture(scope="module")
def mpc():
    return MpcController(PARAMS, MpcConfig())


def test_sampler_window_shape_hold_and_sign_continuity():
    traj = Circle(2.0, 5.0, duration=1.0, yaw_follow=True)
    s = ReferenceSampler(traj, 20, 0.05)
    ref = s.window(0.5)
    assert all(len(getattr(ref, f)) == 21 for f in ref.__dataclass_fields__)
    np.testing.assert_allclose(ref.t, 0.5 + 0.05 * np.arange(21))
    # Past the end the trajectory's last sample is held.
    np.testing.assert_allclose(ref.p[-1], ref.p[11])
    assert np.all(np.einsum("ij,ij->i", ref.q[1:], ref.q[:-1]) > 0.0)
    # The interpolation table matches the trajectory between its rows (0.1 mm at 5 ms).
    exact = traj.sample(ref.t[:10])
    np.testing.assert_allclose(ref.p[:10], exact.p, atol=1e-4)
    np.testing.assert_allclose(ref.thrust[:10], exact.thrust, rtol=1e-3)
    np.testing.assert_allclose(np.cos(ref.yaw[:10] - exact.yaw), 1.0, atol=1e-6)


def test_drag_aware_reference_is_a_trajectory_of_the_mpc_model(mpc):
    """Integrating the model (with drag) under the reference inputs reproduces the
    reference states: the flatness feed-forward and the model agree."""
    traj = Circle(2.0, 6.0, duration=5.0, yaw_follow=False)
    h = 0.002
    ref = ReferenceSampler(traj, 500, h, PARAMS.rotor_drag, resolution=h / 4).window(0.3)
    x = np.concatenate([ref.p[0], ref.v[0], ref.q[0]])
    for i in range(len(ref) - 1):
        u = 0.5 * (np.r_[ref.thrust[i], ref.omega[i]] + np.r_[ref.thrust[i + 1], ref.omega[i + 1]])
        x = np.asarray(mpc.step(x, u, NOMINAL_DISTURBANCE, h)).ravel()
    # Integration error only; ignoring drag in the feed-forward would be off by about 1 m.
    np.testing.assert_allclose(x[:3], ref.p[-1], atol=1e-4)
    np.testing.assert_allclose(x[3:6], ref.v[-1], atol=1e-4)
    assert quat.angle_between(x[6:], ref.q[-1]) < 1e-4


def test_on_reference_the_command_is_the_feed_forward(mpc):
    traj = Circle(2.0, 5.0, duration=5.0)
    sampler = ReferenceSampler(traj, 20, 0.05, PARAMS.rotor_drag)
    mpc.reset()
    for t in (0.50, 0.51, 0.52):
        cmd = mpc.update(t, NavState(t, *np.split(on_reference(sampler, t), [3, 6])), traj)
    ref = sampler.window(0.52)
    assert cmd.ok
    assert abs(cmd.thrust - ref.thrust[0]) < 0.05 * ref.thrust[0]
    np.testing.assert_allclose(cmd.body_rates, ref.omega[0], atol=0.05)
    np.testing.assert_allclose(cmd.angular_accel, ref.omega_dot[0])


def test_converges_to_hover_from_an_offset_within_the_input_bounds(mpc):
    hover = Circle(0.0, 0.0, duration=10.0)
    q0 = quat.exp(np.array([0.3, -0.2, 0.8]))
    mpc.reset()
    errors, cmds, _ = fly(mpc, hover, 3.0, np.r_[1.0, -0.8, 0.5, 0.5, 0.0, -0.5, q0])
    assert errors[0] > 1.0 and errors[-1] < 0.01
    planned = [c for c in cmds if c.source == "mpc"]
    thrust = np.array([c.thrust for c in planned])
    rates = np.array([c.body_rates for c in planned])
    lo, hi = mpc.thrust_bounds
    assert np.all((thrust >= lo - 1e-9) & (thrust <= hi + 1e-9))
    assert np.all(np.abs(rates) <= np.asarray(PARAMS.body_rate_max) + 1e-9)
    # Far from the plan, the first cold-started solves may be rejected (the Pilot's
    # fallback flies, counted); once the warm start has caught up every solve is used.
    assert all(c.source == "mpc" for c in cmds[10:])


@pytest.mark.parametrize("max_iter", [MpcConfig().max_iter, 3])
def test_thrust_limit_with_ten_percent_mass_error_stays_stable(max_iter):
    """A circle needing 35 m/s² of the 40 available while the vehicle is 10 % heavier than
    modelled: the nominal plan runs out of thrust. The loop must stay bounded, and the
    thrust-scale estimate must find the mass error. (With one iteration, real-time
    iteration, this case diverges to metres of error: why the default is two.)"""
    accel, radius = 33.6, 3.0
    traj = Circle(radius, np.sqrt(accel * radius), duration=6.0)
    controller = MpcController(PARAMS, MpcConfig(max_iter=max_iter))
    ref = traj.sample(0.0)
    x0 = np.r_[ref.p[0] + [0.2, 0.0, 0.0], ref.v[0], ref.q[0]]
    errors, cmds, pilot = fly(controller, traj, 4.0, x0, d_true=np.r_[0.0, 0.0, 0.0, 1.0 / 1.1])
    assert controller.failures == 0
    assert np.max(errors[100:]) < 0.25
    thrust = np.array([c.thrust for c in cmds])
    # The limit is really reached, and never exceeded.
    assert np.mean(thrust >= controller.thrust_bounds[1] - 1e-6) > 0.2
    assert thrust.max() <= controller.thrust_bounds[1] + 1e-9
    assert abs(pilot.disturbance.thrust_scale - 1.0 / 1.1) < 0.01


def test_disturbance_estimation_removes_the_steady_error():
    traj = Circle(2.0, 5.0, duration=6.0)
    x0 = np.r_[traj.sample(0.0).p[0], traj.sample(0.0).v[0], traj.sample(0.0).q[0]]
    d_true = np.r_[0.8, -0.5, 0.3, 1.0 / 1.1]
    rmse = {}
    for enabled in (True, False):
        controller = MpcController(PARAMS, MpcConfig(disturbance=DisturbanceConfig(enabled=enabled)))
        errors, _, _ = fly(controller, traj, 4.0, x0, d_true=d_true)
        rmse[enabled] = np.sqrt(np.mean(errors[200:] ** 2))
    assert rmse[True] < 0.012 and rmse[False] > 4 * rmse[True]


def test_solver_failure_is_reported_and_the_pilot_flies_its_fallback(mpc):
    traj = Circle(0.0, 0.0, duration=10.0)
    tilted = quat.exp(np.array([0.4, 0.0, 0.0]))
    state = NavState(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), tilted)
    mpc.reset()
    before = mpc.failures
    mpc.fail_next()
    cmd = mpc.update(0.0, state, traj)
    assert not cmd.ok and mpc.failures == before + 1
    assert np.all(np.isfinite(cmd.body_rates)) and mpc.thrust_bounds[0] <= cmd.thrust <= mpc.thrust_bounds[1]
    nan_state = NavState(0.03, np.full(3, np.nan), np.zeros(3), tilted)
    cmd = mpc.update(0.03, nan_state, traj)
    assert not cmd.ok and np.isfinite(cmd.thrust) and np.all(np.isfinite(cmd.body_rates))
    assert mpc.failures == before + 2

    pilot = Pilot(mpc, PARAMS, ThrustModel(thrust_max=PARAMS.thrust_max), config=PilotConfig(solve_budget_ms=None))
    pilot.reset()
    mpc.fail_next()
    flown = pilot.command(0.0, 0.0, state, traj)
    assert flown.source == "fallback" and pilot.counters["solver_failure"] == 1
    assert flown.body_rates[0] < 0.0  # the geometric fallback rolls back level
    good = pilot.command(0.01, 0.01, NavState(0.01, state.p, state.v, tilted), traj)
    assert good.source == "mpc"


def test_the_observer_is_fed_the_thrust_that_was_flown():
    """The fallback's thrust, not the failed solver's, explains the next state change:
    a vehicle that hovers on a fallback must not look like one with a thrust error."""
    traj = Circle(0.0, 0.0, duration=10.0)
    mpc = MpcController(PARAMS, MpcConfig())
    x0 = np.r_[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, quat.IDENTITY]
    mpc.fail_next(200)
    _, cmds, pilot = fly(mpc, traj, 2.0, x0)
    assert all(c.source == "fallback" for c in cmds)
    assert abs(pilot.disturbance.thrust_scale - 1.0) < 0.01
    assert np.all(np.abs(pilot.disturbance.accel) < 0.05)


def test_warm_start_saves_iterations():
    """Mid-flight, the previous plan shifted by the elapsed time is nearly the new optimum;
    a cold start (reference inputs rolled out from the state) needs more SQP iterations."""
    traj = Circle(2.0, 5.0, duration=5.0)
    controller = MpcController(PARAMS, MpcConfig(max_iter=20, tol=1e-6))
    x0 = np.r_[traj.sample(0.0).p[0] + [0.1, 0.0, 0.0], traj.sample(0.0).v[0], traj.sample(0.0).q[0]]
    fly(controller, traj, 0.5, x0)
    warm = controller.iterations[-10:]
    cold = []
    fresh = MpcController(PARAMS, MpcConfig(max_iter=20, tol=1e-6))
    for k in range(10):
        t = 0.4 + 0.01 * k
        ref = traj.sample(t)
        fresh.reset()
        fresh.update(t, NavState(t, ref.p[0] + [0.01, 0.0, 0.0], ref.v[0], ref.q[0]), traj)
        cold.append(fresh.iterations[-1])
    assert np.mean(warm) < np.mean(cold)


def test_disturbance_estimator_converges_and_stays_bounded():
    est = DisturbanceEstimator(PARAMS, DisturbanceConfig(accel_max=2.0))
    rng = np.random.default_rng(1)
    a_ext, k, h = np.array([0.5, -0.3, 0.2]), 0.9, 0.01
    v, q = np.zeros(3), quat.IDENTITY
    for i in range(3000):
        q = quat.exp(np.array([0.4 * np.sin(0.7 * i * h), 0.4 * np.cos(1.1 * i * h), 0.0]))
        c = 12.0 + 3.0 * np.sin(0.5 * i * h)
        R = quat.to_matrix(q)
        accel = k * c * R[:, 2] - [0, 0, PARAMS.gravity] - R @ (np.asarray(PARAMS.rotor_drag) * (R.T @ v)) + a_ext
        est.update(NavState(i * h, np.zeros(3), v + rng.normal(0.0, 0.01, 3), q), c if i else None)
        v = v + accel * h
    np.testing.assert_allclose(est.accel, a_ext, atol=0.15)
    assert abs(est.thrust_scale - k) < 0.02
    for i in range(100):  # a wild stretch of state estimates cannot push it past its bounds
        est.update(NavState((3000 + i) * h, np.zeros(3), rng.normal(0.0, 30.0, 3), q), 10.0)
    assert np.all(np.abs(est.accel) <= 2.0)
    assert est.config.thrust_scale_min <= est.thrust_scale <= est.config.thrust_scale_max
