"""Faults in flight (sitl.faults): parsing, the injector, and one lockstep flight per fault
kind under the service's failsafe rules, each asserting its stated expectation.

Flights: hover at (0, 0, 1), MPC on the EKF, GNSS delayed 0.4 s (compensated), seed 0; a
fault that fails safe flies alone (5 s hover, fault at trajectory time 2 s), the ones that
are flown through share one 12 s hover. The failsafe settings are the service's
(config/companion.toml: IMU 0.1 s, GNSS 1 s, RTK below float for 1 s, 50 fallback ticks,
2 m tracking error).
"""
import json
from dataclasses import replace

import numpy as np
import pytest

from companion.cli import main
from companion.experiments import fly_experiment, load_settings, make_trajectory
from estimator import AttitudeSample, FixQuality, GnssFix, ImuSample, MagSample
from estimator import quaternion as quat
from sitl.faults import FAULT_KINDS, Fault, FaultConfig, FaultInjector, parse_fault

DELAY = 0.4
T = 2.0


@pytest.fixture(scope="module")
def hover():
    return make_trajectory("hover", duration=5.0)


@pytest.fixture(scope="module")
def settings():
    s = load_settings()
    sim = replace(s.sim, gnss=replace(s.sim.gnss, latency=DELAY))
    return replace(s, sim=sim, estimator=replace(s.estimator, gnss_latency_s=DELAY),
                   lockstep=replace(s.lockstep, keep_measurements=True))


def _fly(trajectory, settings, *faults):
    return fly_experiment(trajectory, settings, "mpc", "ekf", 0, faults)


def _companion_events(m):
    return [e for e in m["failsafe_events"] if e["source"] == "companion"]


def _never_resumes(log, after_tau):
    """No setpoint reached the FC after ``after_tau`` and the FC never went back to offboard."""
    later = log.tau > after_tau
    assert not log.commanded[later].any()
    first_off = np.flatnonzero(later & (log.fc_mode != 1))[0]
    assert not (log.fc_mode[first_off:] == 1).any()


# --- parsing and the injector (no flight) ------------------------------------------------

def test_parse_fills_in_each_kinds_defaults():
    c = FaultConfig()
    assert parse_fault("gps_loss@3:1") == Fault("gps_loss", 3.0, 1.0)
    assert parse_fault("gps_loss@3") == Fault("gps_loss", 3.0, None)  # permanent
    assert parse_fault("gps_glitch@2") == Fault("gps_glitch", 2.0, c.glitch_s, c.glitch_m)
    assert parse_fault("gps_glitch@2:1=10") == Fault("gps_glitch", 2.0, 1.0, 10.0)
    assert parse_fault("imu_gap@1.5") == Fault("imu_gap", 1.5, 0.05)
    assert parse_fault("fc_clock_jump@1=-0.2") == Fault("fc_clock_jump", 1.0, None, -0.2)
    assert parse_fault("rtk_float@0", replace(c, float_sigma_m=0.3)).magnitude == 0.3
    assert {parse_fault(f"{k}@1").kind for k in FAULT_KINDS} == set(FAULT_KINDS)


@pytest.mark.parametrize("spec, message", [
    ("gps_loss", "expected KIND@T"),
    ("gps_lost@3", "unknown kind 'gps_lost'"),
    ("gps_loss@x", "T 'x' is not a number"),
    ("gps_loss@-1", "T must be >= 0"),
    ("gps_loss@3:0", "DURATION must be > 0"),
    ("gps_loss@3:nan", "must be finite"),
    ("gps_loss@3=2", "gps_loss takes no magnitude"),
    ("gps_glitch@3=-5", "out of range"),
    ("fc_clock_jump@3=0", "not 0"),
])
def test_parse_errors_name_the_problem(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_fault(spec)


def _fix(t, position=(1.0, 2.0, 3.0)):
    return GnssFix(t, np.array(position), np.full(3, 0.01), FixQuality.RTK_FIXED, velocity=np.zeros(2))


def test_injector_changes_fixes_like_a_receiver_and_drops_what_is_lost():
    inj = FaultInjector([Fault("rtk_float", 1.0, 1.0, 0.2), Fault("gps_glitch", 3.0, 0.2, 5.0),
                         Fault("gps_loss", 4.0, 1.0)], seed=1)
    inj.start(10.0)
    before = inj.deliver(10.5, _fix(10.5), 10.5)[1]  # before the window: untouched
    assert before.fix_quality == FixQuality.RTK_FIXED and np.allclose(before.position, [1, 2, 3])
    _, f = inj.deliver(11.0, _fix(11.0), 11.0)
    assert f.fix_quality == FixQuality.RTK_FLOAT
    np.testing.assert_allclose(f.sigma, [0.2, 0.2, 0.4])
    assert 0.0 < np.linalg.norm(f.position - [1, 2, 3]) < 2.0  # a float solution's error, about σ
    assert inj.deliver(12.0, _fix(12.0), 12.0)[1].fix_quality == FixQuality.RTK_FIXED  # window is [1, 2)
    _, g = inj.deliver(13.0, _fix(13.0), 13.0)
    np.testing.assert_allclose(g.position, [6.0, 2.0, 3.0])
    np.testing.assert_allclose(g.sigma, 0.01)  # the receiver does not know
    assert inj.deliver(14.2, _fix(14.2), 14.2) is None
    assert inj.affected == [1, 1, 1]


def test_injector_fc_stream_faults():
    imu = lambda t: ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.8]))
    att = lambda t: AttitudeSample(t, np.array([1.0, 0, 0, 0]))
    inj = FaultInjector([Fault("imu_gap", 1.0, 0.05), Fault("fc_link_loss", 2.0, 0.5)])
    inj.start(0.0)
    assert inj.deliver(1.02, imu(1.02), 1.02) is None
    assert inj.deliver(1.02, att(1.02), 1.02) is not None  # only the IMU stream has the gap
    assert inj.deliver(1.05, imu(1.05), 1.05) is not None
    assert inj.deliver(2.1, att(2.1), 2.1) is None and not inj.fc_link_up(2.1) and inj.setpoint_lost(2.1)
    assert inj.fc_link_up(2.5) and not inj.setpoint_lost(2.5)
    mag = FaultInjector([Fault("mag_interference", 0.0, None, 0.5), Fault("mag_loss", 5.0, None)])
    mag.start(0.0)
    np.testing.assert_allclose(mag.deliver(1.0, MagSample(1.0, np.array([0.0, 0.45, -0.9])), 1.0)[1].field,
                               [0.5, 0.45, -0.9])
    assert mag.deliver(6.0, MagSample(6.0, np.zeros(3)), 6.0) is None


def test_fc_clock_jump_is_absorbed_by_the_link_clock_map_unless_it_is_bypassed():
    imu = lambda t: ImuSample(t, np.zeros(3), np.zeros(3))
    for mapped in (True, False):
        inj = FaultInjector([Fault("fc_clock_jump", 1.0, 1.0, 0.5)], FaultConfig(map_fc_clock=mapped))
        inj.start(0.0)
        stamps = [inj.deliver(t, imu(t), t)[0] - t for t in np.arange(0.0, 3.0, 0.0025)]
        if mapped:
            np.testing.assert_allclose(stamps, 0.0, atol=1e-12)
            assert inj.fc_clock_resets == 2  # the step forward and the step back
        else:
            assert max(stamps) == pytest.approx(0.5) and min(stamps) == 0.0


# --- flights ----------------------------------------------------------------------------
# Faults that are flown through share one 12 s hover, spaced so that each is over (the
# estimate re-converged) before the next; each test reads its own fault's window.

RIDDEN = ("gps_loss@1:0.8", "gps_glitch@3", "mag_interference@5:1", "imu_gap@7", "solver_failure@8:0.5",
          "rtk_single@9.5:0.6", "fc_clock_jump@10.5", "mag_loss@11")


@pytest.fixture(scope="module")
def ridden(settings):
    return _fly(make_trajectory("hover", duration=12.0), settings, *RIDDEN)


def _window(log, a, b):
    return (log.tau >= a) & (log.tau < b)


def _est_error_max(log, a, b):
    w = _window(log, a, b)
    return float(np.max(np.linalg.norm(log.est_p[w] - log.p[w], axis=1)))


def _est_step_max(log, a, b):
    """Largest tick-to-tick jump of the estimation error in [a, b)."""
    e = log.est_p - log.p
    idx = np.flatnonzero(_window(log, a, b))
    return float(np.max(np.linalg.norm(e[idx] - e[idx - 1], axis=1)))


def _est_yaw_max_deg(log, a, b):
    """Largest heading error of the estimate in [a, b): yaw of the error rotation, degrees."""
    w = _window(log, a, b)
    q_err = quat.multiply(log.est_q[w], quat.conjugate(log.q[w]))
    return float(np.max(np.abs(np.degrees(quat.wrap_angle(quat.to_euler(q_err)[:, 2])))))


def _tracking_max(log, trajectory, a, b):
    w = _window(log, a, b)
    return float(np.max(np.linalg.norm(log.p[w] - trajectory.sample(log.tau[w]).p, axis=1)))


def test_faults_that_are_flown_through_trigger_no_failsafe(ridden):
    m, _ = ridden
    assert m["failsafe_events"] == [] and m["completed"] and not m["crashed"]
    assert [m[f"fault_{i}_outcome"] for i in range(len(RIDDEN))] == ["continue"] * len(RIDDEN)


def test_gps_loss_shorter_than_the_timeout_is_flown_through(ridden):
    m, log = ridden
    assert m["faults"][0]["affected"] == 4  # 4 fixes at 5 Hz: 1.0 s between fixes, not > 1.0
    assert m["fault_0_tracking_position_rmse_m_during"] < 0.03
    assert _est_error_max(log, 1.0, 2.8) < 0.08  # dead reckoning on the IMU, then the delayed fixes


def test_gps_glitch_of_5_m_is_rejected_by_the_gate(ridden):
    m, log = ridden
    gnss = m["estimator_health"]["gnss"]
    assert m["faults"][1]["affected"] == 1 and gnss["rejected"] == 1 and gnss["recovered"] == 0
    assert _est_step_max(log, 3.0, 4.0) < 0.05  # the fix lands 0.4 s late: the estimate does not jump
    assert _est_error_max(log, 3.0, 4.0) < 0.06


def test_mag_interference_is_rejected_and_the_heading_holds(ridden):
    m, log = ridden
    mag = m["estimator_health"]["mag"]
    assert m["faults"][2]["affected"] >= 2 and mag["rejected"] >= 2 and mag["recovered"] == 0
    assert _est_yaw_max_deg(log, 5.0, 7.0) < 6.0


def test_imu_gap_of_50_ms_is_below_the_imu_timeout(ridden, settings):
    m, log = ridden
    assert m["faults"][3]["affected"] == 20  # 50 ms at 400 Hz
    assert settings.failsafe.imu_timeout_s == 0.1  # the service's: no "IMU stale"
    assert _est_error_max(log, 7.0, 8.0) < 0.06


def test_solver_failures_are_flown_on_the_fallback(ridden):
    m, log = ridden
    assert m["controller_fallbacks"] == 50 and m["faults"][4]["affected"] == 50
    assert _tracking_max(log, make_trajectory("hover", duration=12.0), 8.0, 9.0) < 0.05


def test_rtk_single_briefly_is_flown_through(ridden):
    m, log = ridden
    assert m["faults"][5]["affected"] == 3
    assert _tracking_max(log, make_trajectory("hover", duration=12.0), 9.5, 10.5) < 0.1


def test_fc_clock_jump_is_absorbed_by_the_link_clock_map(ridden):
    m, log = ridden
    assert m["faults"][6]["fc_clock_resets"] == 1
    assert m["estimator_health"]["imu_rejected"] == 0
    assert _est_error_max(log, 10.5, 11.0) < 0.06


def test_mag_loss_is_flown_on_the_gyro_heading(ridden):
    m, log = ridden
    t0 = log.t[0] - log.tau[0]  # process time of trajectory time 0
    assert max(s.t for s in log.measurements["mag"]) < t0 + 11.0
    assert _est_yaw_max_deg(log, 11.0, 12.0) < 6.0


def test_rtk_float_is_flown_with_r_following_the_receiver(settings):
    hover = make_trajectory("hover", duration=7.0)
    m, log = _fly(hover, settings, "rtk_float@1:3")
    floats = [f for f in log.measurements["gnss"] if f.fix_quality == FixQuality.RTK_FLOAT]
    assert len(floats) == 15 and all(np.allclose(f.sigma, [0.2, 0.2, 0.4]) for f in floats)
    assert m["failsafe_events"] == [] and m["fault_0_outcome"] == "continue" and m["completed"]
    # Entering float the fixes step by about σ; with R following, the estimate does not.
    assert m["fault_0_estimation_error_step_max_m_during"] < 0.05
    assert m["estimator_health"]["gnss"]["rejected"] == 0
    # Back on fixed (first fix 0.4 s after the end), the estimate returns to the RTK solution.
    assert _est_error_max(log, 4.6, 7.0) < 0.05


def test_gps_loss_longer_than_the_timeout_holds_when_gnss_goes_stale(hover, settings):
    m, log = _fly(hover, settings, "gps_loss@2:2")
    # The 1.5 s timeout runs out from the last fix's arrival (0.2-0.4 s after T).
    [e] = _companion_events(m)
    assert (e["action"], e["reason"]) == ("hold", "GNSS stale") and T + 1.7 - 1e-6 <= e["t"] <= T + 1.91
    assert m["fault_0_outcome"] == "hold" and m["fc_final_mode"] == "hold" and not m["completed"]
    _never_resumes(log, e["t"])


def test_rtk_single_longer_than_degraded_fix_s_holds(hover, settings):
    m, log = _fly(hover, settings, "rtk_single@2:3")
    [e] = _companion_events(m)
    # First single fix arrives 0.4 s after T (delay), plus degraded_fix_s = 1 s.
    assert (e["action"], e["reason"]) == ("hold", "RTK lost") and T + 1.4 - 1e-6 <= e["t"] <= T + 1.61
    assert m["fault_0_outcome"] == "hold"
    _never_resumes(log, e["t"])


@pytest.mark.slow
def test_gps_offset_that_persists_is_believed_after_recovery_and_lands(hover, settings):
    m, log = _fly(hover, settings, "gps_glitch@1:3.5")
    # The gate rejects for recovery_time_s (2 s), then believes the 5 m offset: the estimate
    # is 5 m from the reference and the service lands.
    [e] = _companion_events(m)
    assert (e["action"], e["reason"]) == ("land", "tracking error too large") and e["t"] < 1.0 + 3.5
    assert m["estimator_health"]["gnss"]["recovered"] >= 1 and m["fault_0_outcome"] == "land"
    assert m["fc_final_mode"] == "land" and not m["crashed"]
    _never_resumes(log, e["t"])


@pytest.mark.slow
def test_mag_interference_that_persists_takes_the_heading_after_recovery(hover, settings):
    # Known limit: after recovery_time_s of rejections the filter believes the disturbed
    # field (a lasting change, by its rule) and nothing else observes yaw in hover.
    m, _ = _fly(hover, settings, "mag_interference@1")
    assert m["estimator_health"]["mag"]["recovered"] >= 1
    assert m["fault_0_estimation_yaw_max_deg"] > 20.0
    assert m["fault_0_outcome"] == "degrade" and m["failsafe_events"] == []


def test_imu_gap_beyond_the_timeout_lands(hover, settings):
    m, log = _fly(hover, settings, "imu_gap@2:0.2")
    [e] = _companion_events(m)
    # Stale 0.1 s after the last sample, which is up to one IMU period before the gap.
    period = 1.0 / settings.estimator.imu_rate_hz
    assert (e["action"], e["reason"]) == ("land", "IMU stale") and T + 0.1 - period - 1e-6 <= e["t"] <= T + 0.115
    assert m["fault_0_outcome"] == "land" and m["fc_final_mode"] == "disarmed"
    _never_resumes(log, e["t"])


@pytest.mark.slow
def test_fc_clock_jump_unmapped_is_caught_by_no_failsafe_rule(hover, settings):
    # What the map is for, and a gap in the rules: stamped 0.5 s ahead, the IMU history
    # holds at "now" the state of 0.5 s ago, the MPC flies on it and the loop goes
    # unstable; the estimate stays on the reference with a small σ, the late fixes are
    # dropped (older than the history), not rejected: no rule fires before the crash.
    s = replace(settings, faults=replace(settings.faults, map_fc_clock=False))
    m, log = _fly(hover, s, "fc_clock_jump@2")
    assert m["crashed"] and m["fault_0_outcome"] == "crash" and m["failsafe_events"] == []
    assert m["fault_0_estimation_position3d_max_m"] > 0.5
    assert m["estimator_health"]["gnss"]["dropped"] > 0


def test_fc_link_loss_hands_the_vehicle_to_the_fc_failsafe_and_never_resumes(hover, settings):
    m, log = _fly(hover, settings, "fc_link_loss@2:1")
    [e] = _companion_events(m)
    assert (e["action"], e["reason"]) == ("land", "IMU stale")
    fc = [x for x in m["failsafe_events"] if x["source"] == "fc"]
    # No setpoint crosses: the FC's offboard-loss timeout (0.5 s) lands it by itself ...
    assert fc[0]["reason"] == "offboard setpoints lost" and fc[0]["action"] == "land"
    assert T + 0.45 <= fc[0]["t"] <= T + 0.51
    # ... the companion's land request gets through on a re-send once the link is back ...
    assert fc[1]["reason"] == "companion request" and T + 1.0 <= fc[1]["t"] <= T + 1.5
    assert fc[-1]["action"] == "disarmed"
    # ... and nothing resumes: no setpoint from the fault on, the FC never back in offboard.
    assert not log.commanded[log.tau >= T].any()
    _never_resumes(log, T)
    assert m["fault_0_outcome"] == "land" and not m["crashed"]


def test_solver_failing_for_good_lands_after_fallback_ticks_max(hover, settings):
    m, log = _fly(hover, settings, "solver_failure@2")
    [e] = _companion_events(m)
    assert (e["action"], e["reason"]) == ("land", "controller on fallback too long")
    # Ticks are 10 ms apart from the take-off, not from trajectory time 0: the first failed
    # solve is the first tick at or after T, the failsafe the tick after the 51st.
    first = float(log.tau[log.tau >= T][0])
    assert e["t"] == pytest.approx(first + 0.51, abs=1e-6)
    assert m["controller_fallbacks"] == 51 and m["fault_0_outcome"] == "land"
    _never_resumes(log, e["t"])


# --- the command line -------------------------------------------------------------------

def test_cli_fly_reports_faults_and_failsafe_events(capsys):
    assert main(["fly", "--trajectory", "hover", "--state", "ekf", "--delay", "0.4",
                 "--fault", "gps_loss@1", "--fault", "mag_loss@5", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [f["kind"] for f in d["faults"]] == ["gps_loss", "mag_loss"]
    assert d["failsafe_events"][0] == {"t": pytest.approx(2.71, abs=0.2), "source": "companion",
                                       "action": "hold", "reason": "GNSS stale"}
    assert d["fault_0_outcome"] == "hold" and d["fault_1_outcome"] == "preempted"
    for key in ("tracking_position_rmse_m_during", "tracking_position_rmse_m_after", "outcome"):
        assert f"fault_0_{key}" in d


@pytest.mark.parametrize("argv, message", [
    (["--fault", "gps_loss"], "expected KIND@T"),
    (["--fault", "gps_loss@30"], "starts after the trajectory ends"),
    (["--fault", "solver_failure@1", "--controller", "geometric"], "needs a controller that can fail"),
])
def test_cli_refuses_bad_faults_with_a_message(capsys, argv, message):
    assert main(["fly", "--trajectory", "hover", *argv]) == 2
    assert message in capsys.readouterr().err
