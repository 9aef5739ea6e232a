"""The flight state machine: phases in order, every failsafe, and that nothing resumes."""
from dataclasses import replace

import numpy as np
import pytest

from companion.flight import FailsafeConfig, FlightDirector, MissionConfig, Observation, Phase
from estimator import FixQuality, NavState
from offboard import HoverTrajectory


def _state(p=(0.0, 0.0, 0.0), sigma_pos=0.01, heading_sigma=0.01):
    P = np.eye(15) * 1e-6
    P[:3, :3] = np.eye(3) * sigma_pos**2
    P[5, 5] = heading_sigma**2
    return NavState(t=0.0, p=np.array(p, float), v=np.zeros(3), q=np.array([1.0, 0, 0, 0]), covariance=P)


def _obs(t, *, armed=False, offboard=False, connected=True, imu=True, gnss=True, fix=FixQuality.RTK_FIXED,
         state=None, fallbacks=0):
    return Observation(t=t, fc_connected=connected, fc_armed=armed, fc_offboard=offboard,
                       last_imu_t=t if imu else None, last_gnss_t=t if gnss else None, gnss_fix=int(fix),
                       mag_seen=True, state=state if state is not None else _state(), consecutive_fallbacks=fallbacks)


MISSION = MissionConfig(start="auto", settle_s=0.5, hover_after_s=0.5, stream_before_offboard_s=0.3)
TRAJ = HoverTrajectory((0.0, 0.0, 1.0), duration=2.0)


def _director(mission=MISSION, failsafe=FailsafeConfig()):
    return FlightDirector(TRAJ, mission, failsafe)


def _fly_to(d: FlightDirector, phase: Phase, dt: float = 0.01, t_max: float = 60.0):
    """Drive a healthy vehicle that obeys every command until ``phase``; returns (t, decisions)."""
    armed = offboard = False
    t, seen = 0.0, []
    while d.phase != phase:
        dec = d.step(_obs(t, armed=armed, offboard=offboard, state=_state(p=(0, 0, 0.0))))
        seen.append(dec)
        armed = armed or "arm" in dec.commands
        offboard = offboard or "start_offboard" in dec.commands
        if "land" in dec.commands:
            armed = offboard = False
        t += dt
        assert t < t_max, f"stuck in {d.phase}"
    return t, seen


def test_phases_in_order_with_auto_start():
    d = _director()
    _, decisions = _fly_to(d, Phase.DONE)
    order = []
    for dec in decisions:
        if not order or order[-1] != dec.phase:
            order.append(dec.phase)
    assert order == [Phase.ALIGNING, Phase.READY, Phase.ARMING, Phase.TAKEOFF, Phase.FLYING, Phase.HOVERING,
                     Phase.LANDING, Phase.DONE]
    # Arming is asked only after the setpoint stream has run its entry time.
    first_arm = next(i for i, dec in enumerate(decisions) if "arm" in dec.commands)
    first_arming = next(i for i, dec in enumerate(decisions) if dec.phase == Phase.ARMING)
    assert (first_arm - first_arming) * 0.01 >= MISSION.stream_before_offboard_s - 0.011
    assert all(dec.idle for dec in decisions[first_arming:first_arm])


def test_takeoff_climbs_from_the_ground_to_the_start_then_flies_the_trajectory():
    d = _director()
    t, _ = _fly_to(d, Phase.TAKEOFF)
    t_takeoff = d.phase_t
    np.testing.assert_allclose(d.takeoff.sample(0.0).p[0], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(d.takeoff.sample(d.takeoff.duration).p[0], [0, 0, 1.0], atol=1e-9)
    assert d.trajectory_t0 == pytest.approx(t_takeoff + d.takeoff.duration + MISSION.settle_s)
    dec = d.step(_obs(t, armed=True, offboard=True))
    flight, tau = dec.track
    assert tau == pytest.approx(t - t_takeoff)
    # One reference for the whole flight: at trajectory time 0 it is the trajectory's start.
    np.testing.assert_allclose(flight.sample(d.trajectory_t0 - t_takeoff).p[0], TRAJ.sample(0.0).p[0], atol=1e-9)
    dec = d.step(_obs(d.trajectory_t0 + 0.005, armed=True, offboard=True, state=_state(p=(0, 0, 1.0))))
    assert d.phase == Phase.FLYING and dec.event[0] == "flying"


def test_rc_start_streams_idle_and_waits_for_the_pilot():
    d = _director(replace(MISSION, start="rc"))
    t, _ = _fly_to(d, Phase.READY)
    for k in range(50):
        dec = d.step(_obs(t + 0.01 * k))
        assert dec.phase == Phase.READY and dec.idle and not dec.commands
    dec = d.step(_obs(t + 1.0, armed=True, offboard=True))
    assert d.phase == Phase.TAKEOFF


def test_not_ready_until_heading_converged_and_rtk_fixed():
    d = _director()
    d.step(_obs(0.0))
    assert d.phase == Phase.ALIGNING
    d.step(_obs(0.1, state=_state(heading_sigma=np.radians(5.0))))
    assert d.phase == Phase.ALIGNING
    d.step(_obs(0.2, fix=FixQuality.RTK_FLOAT))
    assert d.phase == Phase.ALIGNING
    d.step(_obs(0.3))
    assert d.phase == Phase.READY


def test_ready_timeout_starts_on_a_heading_that_never_converges_only_when_configured():
    wide = _state(heading_sigma=np.radians(5.0))
    d = _director()
    for k in range(3000):
        d.step(_obs(0.01 * k, state=wide))
    assert d.phase == Phase.ALIGNING  # the vehicle's default: wait for the σ
    d = _director(replace(MISSION, ready_timeout_s=20.0))
    for k in range(3000):
        dec = d.step(_obs(0.01 * k, state=wide))
        if d.phase == Phase.READY:
            break
    assert dec.event[0] == "ready" and dec.event[1]["reason"] == "alignment timeout"
    assert 20.0 <= 0.01 * k <= 20.02


def test_refuses_to_fly_a_vehicle_already_armed_at_start():
    d = _director()
    dec = d.step(_obs(0.0, armed=True, offboard=True))
    assert d.phase == Phase.FAILSAFE and "already armed" in d.failsafe_reason and dec.commands == ()


@pytest.mark.parametrize("connected_before", [False, True])
def test_ticks_before_the_first_heartbeat_do_not_count_as_disarmed(connected_before):
    """The service ticks at once; until a heartbeat the FC's armed state is unknown. An
    armed first heartbeat must still be refused, and nothing is ever sent to arm or fly."""
    d = _director()
    for k in range(100):  # 1 s with every sensor present but no heartbeat through yet
        dec = d.step(replace(_obs(0.01 * k), fc_connected=connected_before, fc_armed=None))
        assert d.phase == Phase.WAITING and not dec.commands and dec.track is None and not dec.idle
    decisions = [d.step(_obs(1.0 + 0.01 * k, armed=True, offboard=True)) for k in range(500)]
    assert d.phase == Phase.FAILSAFE and "already armed" in d.failsafe_reason
    assert not any(dec.commands or dec.track or dec.idle for dec in decisions)


def test_a_disarmed_first_heartbeat_after_unknown_ticks_proceeds():
    d = _director()
    for k in range(100):
        d.step(replace(_obs(0.01 * k), fc_armed=None))
    assert d.phase == Phase.WAITING
    _, decisions = _fly_to(d, Phase.TAKEOFF)
    assert any("arm" in dec.commands for dec in decisions)


@pytest.mark.parametrize("fault, action", [
    (dict(connected=False), ()),
    (dict(offboard=False), ()),
    (dict(imu=False), ("land",)),
    (dict(gnss=False), ("hold",)),
    (dict(state=_state(sigma_pos=2.0)), ("land",)),
    (dict(state=_state(p=(5.0, 0, 1.0))), ("land",)),
    (dict(fallbacks=10_000), ("land",)),
])
def test_each_failsafe_hands_control_back_and_never_resumes(fault, action):
    d = _director()
    t, _ = _fly_to(d, Phase.FLYING)
    kw = dict(armed=True, offboard=True, state=_state(p=(0, 0, 1.0)))
    kw.update(fault)
    dec = d.step(_obs(t, **kw))
    assert d.phase == Phase.FAILSAFE and dec.commands == action and dec.event[0] == "failsafe"
    # Healthy again: still no setpoints, no commands, ever.
    for k in range(1, 200):
        dec = d.step(_obs(t + 0.01 * k, armed=True, offboard=True, state=_state(p=(0, 0, 1.0))))
        assert dec.phase == Phase.FAILSAFE and dec.track is None and not dec.idle and not dec.commands


def test_rtk_float_is_flown_but_single_for_longer_than_allowed_holds():
    d = _director(failsafe=FailsafeConfig(degraded_fix_s=0.5))
    t, _ = _fly_to(d, Phase.FLYING)
    kw = dict(armed=True, offboard=True, state=_state(p=(0, 0, 1.0)))
    for k in range(100):
        d.step(_obs(t + 0.01 * k, fix=FixQuality.RTK_FLOAT, **kw))
    assert d.phase in (Phase.FLYING, Phase.HOVERING)
    t += 1.0
    for k in range(40):
        d.step(_obs(t + 0.01 * k, fix=FixQuality.SINGLE, **kw))
    assert d.phase in (Phase.FLYING, Phase.HOVERING), "single for 0.4 s is tolerated"
    for k in range(40, 60):
        d.step(_obs(t + 0.01 * k, fix=FixQuality.SINGLE, **kw))
    assert d.phase == Phase.FAILSAFE and d.failsafe_reason == "RTK lost"


def test_arming_refused_gives_up_without_flying():
    d = _director(replace(MISSION, arming_timeout_s=2.0))
    t, _ = _fly_to(d, Phase.ARMING)
    for k in range(300):
        d.step(_obs(t + 0.01 * k))  # the FC never arms
    assert d.phase == Phase.FAILSAFE and "refused" in d.failsafe_reason
    assert d.step(_obs(t + 5.0)).commands == ()


@pytest.mark.parametrize("heading_deg", [90.0, -170.0, 0.0])
def test_takeoff_turns_from_the_vehicles_heading_to_the_trajectorys_within_the_rate_limit(heading_deg):
    """PX4 spawns facing north while hover/line face east: the climb starts at the vehicle's
    heading and ends at the trajectory's, smoothly, never a yaw step."""
    from estimator import quaternion as quat

    h = np.radians(heading_deg)
    q = np.array([np.cos(h / 2), 0.0, 0.0, np.sin(h / 2)])
    d = _director()
    armed = offboard = False
    t = 0.0
    while d.phase != Phase.TAKEOFF:
        dec = d.step(_obs(t, armed=armed, offboard=offboard, state=replace(_state(), q=q)))
        armed = armed or "arm" in dec.commands
        offboard = offboard or "start_offboard" in dec.commands
        t += 0.01
    times = np.linspace(0.0, d.takeoff.duration, 2001)
    ref = d.takeoff.flat(times)
    assert quat.wrap_angle(ref.yaw[0] - h) == pytest.approx(0.0, abs=1e-9)
    assert quat.wrap_angle(ref.yaw[-1] - TRAJ.sample(0.0).yaw[0]) == pytest.approx(0.0, abs=1e-9)
    assert np.max(np.abs(np.diff(ref.yaw))) < np.radians(1.0)  # continuous
    assert np.max(np.abs(ref.yaw_rate)) <= np.radians(MISSION.takeoff_yaw_rate_deg) + 1e-9
    assert abs(ref.yaw_rate[0]) < 1e-9 and abs(ref.yaw_rate[-1]) < 1e-9  # rest to rest
    np.testing.assert_allclose(ref.p[-1], [0, 0, 1.0], atol=1e-9)
