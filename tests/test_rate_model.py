"""The FC's body-rate response: identification from commanded vs measured rates, and the
MPC that models it flying a plant that lags like PX4's rate loop."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from estimator import NavState
from estimator import quaternion as quat
from offboard import codegen
from offboard.model import VehicleParams
from offboard.mpc import MpcConfig, MpcController, model_step_function, substeps_for
from offboard.rate_model import identify_rates
from offboard.thrust_model import motor_lag

from test_mpc import Circle, fly

PARAMS = VehicleParams()
PX4_TAU = (0.09, 0.09, 0.19)


def test_identify_rates_recovers_the_time_constants_through_gyro_noise():
    rng = np.random.default_rng(0)
    tau = np.array([0.05, 0.09, 0.19])
    t_cmd = np.arange(0.0, 20.0, 0.01)
    # Random steps held 0.1-0.5 s, per axis.
    hold = np.repeat(rng.normal(0.0, 2.0, (len(t_cmd) // 20 + 1, 3)), 20, axis=0)[:len(t_cmd)]
    t = np.arange(0.0, 20.0, 0.0025)
    fine = hold[np.clip(np.searchsorted(t_cmd, t - 0.00125, side="right") - 1, 0, None)]
    truth = np.column_stack([motor_lag(fine[:, i], 0.0025, tau[i]) for i in range(3)])
    fit = identify_rates(t_cmd, hold, t, truth + rng.normal(0.0, 0.05, truth.shape))
    np.testing.assert_allclose(fit.time_constant, tau, rtol=0.05)
    assert np.all(fit.residual_rms < 0.06)
    assert "rate_time_constant = [" in fit.toml()


def test_identify_rates_refuses_an_axis_that_was_not_excited():
    t_cmd = np.arange(0.0, 5.0, 0.01)
    cmd = np.zeros((len(t_cmd), 3))
    cmd[:, 0] = np.sign(np.sin(3.0 * t_cmd))
    t = np.arange(0.0, 5.0, 0.0025)
    measured = np.zeros((len(t), 3))
    measured[:, 0] = np.interp(t, t_cmd, cmd[:, 0])
    with pytest.raises(ValueError, match="pitch, yaw"):
        identify_rates(t_cmd, cmd, t, measured)


def lagged_plant(tau=PX4_TAU, h=0.01):
    return model_step_function(PARAMS, tau, substeps_for(h, tau))


def test_rate_model_reference_leads_the_lag_and_the_mpc_starts_from_the_measured_rate():
    """On the reference, with the flown rate on its reference too, the command is the rate
    that the lag turns into the reference rate: ω_ref + τ ω̇_ref."""
    traj = Circle(2.0, 5.0, duration=5.0, yaw_follow=True)
    mpc = MpcController(PARAMS, MpcConfig(rate_time_constant=PX4_TAU, compile="off"))
    assert mpc.nx == 13
    from offboard.sampler import ReferenceSampler

    sampler = ReferenceSampler(traj, *mpc.reference_grid, PARAMS.rotor_drag)
    for t in (0.5, 0.51, 0.52):
        ref = sampler.window(t)
        cmd = mpc.command(NavState(t, ref.p[0], ref.v[0], ref.q[0], omega=ref.omega[0]), ref)
    assert cmd.ok
    np.testing.assert_allclose(cmd.body_rates, ref.omega[0] + np.asarray(PX4_TAU) * ref.omega_dot[0], atol=0.05)
    pred = mpc.prediction
    assert pred.states.shape == (21, 13) and pred.inputs.shape == (20, 4)
    np.testing.assert_allclose(pred.t, 0.52 + 0.05 * np.arange(21))
    np.testing.assert_allclose(pred.states[0, 10:], ref.omega[0])


def test_on_a_lagging_rate_loop_only_the_rate_model_tracks():
    traj = Circle(2.0, 5.0, duration=5.0, yaw_follow=True)
    ref = traj.sample(0.0)
    x0 = np.r_[ref.p[0] + [0.05, 0.0, 0.0], ref.v[0], ref.q[0], ref.omega[0]]
    rmse = {}
    for modelled in (True, False):
        cfg = MpcConfig(rate_time_constant=PX4_TAU if modelled else (0.0, 0.0, 0.0), compile="off")
        try:
            errors, cmds, _ = fly(MpcController(PARAMS, cfg), traj, 3.0, x0, plant=lagged_plant())
            rmse[modelled] = float(np.sqrt(np.mean(errors[100:] ** 2)))
        except AssertionError:  # the state left the finite numbers: diverged
            rmse[modelled] = np.inf
    assert rmse[True] < 0.02
    assert rmse[False] > 3.0 * rmse[True]


def test_mixed_zero_and_positive_time_constants_are_refused():
    with pytest.raises(ValueError, match="rate_time_constant"):
        MpcConfig(rate_time_constant=(0.09, 0.0, 0.19))


def test_compiled_problem_is_cached_and_solves_like_the_interpreted_one(tmp_path, monkeypatch, caplog):
    if codegen.c_compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path))
    cfg = MpcConfig(horizon=5)
    traj = Circle(2.0, 5.0, duration=5.0)
    compiled = MpcController(PARAMS, cfg)
    assert compiled.compiled is not None and compiled.compiled.parent == tmp_path / "casadi"
    built = compiled.compiled.stat().st_mtime_ns
    with caplog.at_level(logging.INFO, logger="offboard.codegen"):
        again = MpcController(PARAMS, cfg)
    assert again.compiled == compiled.compiled and again.compiled.stat().st_mtime_ns == built
    assert "compiling" not in caplog.text
    interpreted = MpcController(PARAMS, MpcConfig(horizon=5, compile="off"))
    assert interpreted.compiled is None
    ref = traj.sample(0.3)
    state = NavState(0.3, ref.p[0] + [0.1, 0.0, 0.0], ref.v[0], quat.normalize(ref.q[0]))
    a, b = compiled.update(0.3, state, traj), interpreted.update(0.3, state, traj)
    assert a.ok and b.ok
    np.testing.assert_allclose(a.body_rates, b.body_rates, atol=1e-6)
    assert a.thrust == pytest.approx(b.thrust, abs=1e-6)


def test_without_a_compiler_the_mpc_runs_interpreted_and_says_so(monkeypatch, caplog):
    monkeypatch.setattr(codegen, "c_compiler", lambda: None)
    with caplog.at_level(logging.WARNING, logger="offboard.codegen"):
        mpc = MpcController(PARAMS, MpcConfig(horizon=5))
    assert mpc.compiled is None and "no C compiler" in caplog.text
    traj = Circle(0.0, 0.0, duration=5.0)
    assert mpc.update(0.0, NavState(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), quat.IDENTITY), traj).ok


def test_lockstep_flight_on_the_px4_lag_profile_with_the_rate_model():
    """The whole loop in lockstep (world, FC with PX4's lag, MPC with the matching model,
    through the Pilot): the line completes and tracks."""
    from companion.config import CONFIG_DIR
    from companion.experiments import fly_experiment, load_settings, make_trajectory

    settings = load_settings([CONFIG_DIR / "fc_px4.toml"])
    assert tuple(settings.sim.fc.rate_lag) == (0.1, 0.1, 0.2) and settings.mpc.rate_model
    result, _ = fly_experiment(make_trajectory("line"), settings, "mpc", "truth", seed=0)
    assert result["completed"] and not result["crashed"]
    assert result["tracking_position_rmse_m"] < 0.02


def test_identify_rates_from_a_recording(tmp_path):
    """What ``companion identify-rates --recording`` reads: the setpoints sent and the
    estimated body rates of a service recording."""
    from companion.experiments import recorded_rates
    from companion.recording import Recorder
    from offboard import PilotCommand

    tau = np.array([0.09, 0.09, 0.19])
    rng = np.random.default_rng(2)
    t_cmd = np.arange(0.0, 12.0, 0.01)
    cmd = np.repeat(rng.normal(0.0, 1.5, (len(t_cmd) // 25 + 1, 3)), 25, axis=0)[:len(t_cmd)]
    omega = np.column_stack([motor_lag(cmd[:, i], 0.01, tau[i]) for i in range(3)])
    path = tmp_path / "flight.mcap"
    with Recorder(path, {"config": {}}) as rec:
        for k, t in enumerate(t_cmd):
            rec.estimate(t + 0.01, NavState(t + 0.01, np.zeros(3), np.zeros(3), quat.IDENTITY, omega=omega[k]))
            rec.setpoint(PilotCommand(t=t, body_rates=cmd[k], thrust_normalized=0.5, angular_accel=np.zeros(3),
                                      thrust=9.8, source="mpc", solve_ms=1.0))
    fit = identify_rates(*recorded_rates(path))
    np.testing.assert_allclose(fit.time_constant, tau, rtol=0.08)
