"""The companion core on its own: measurements in, actions out, no threads, no clock."""
import numpy as np
import pytest

from companion.core import CompanionCore
from companion.flight import FailsafeConfig, MissionConfig, Phase
from estimator import FixQuality, GnssFix, ImuSample, MagSample, NavState
from links import FcStatus
from offboard import GeometricConfig, GeometricController, HoverTrajectory, Pilot, ThrustModel, VehicleParams

MISSION = MissionConfig(start="auto", settle_s=0.5, hover_after_s=0.5, stream_before_offboard_s=0.3,
                        command_retry_s=0.1)
TRAJ = HoverTrajectory((0.0, 0.0, 1.0), duration=1.0)
TRUTH = NavState(t=0.0, p=np.zeros(3), v=np.zeros(3), q=np.array([1.0, 0, 0, 0]), covariance=np.zeros((15, 15)))


def _core(timeout=0.5):
    params = VehicleParams()
    pilot = Pilot(GeometricController(params, GeometricConfig()), params, ThrustModel(), None)
    return CompanionCore(pilot, TRAJ, MISSION, FailsafeConfig(), heartbeat_timeout_s=timeout)


def _sensors(core, t):
    core.ingest(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81])), t)
    core.ingest(GnssFix(t, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FIXED), t)
    core.ingest(MagSample(t, np.array([0.4, 0.0, -0.9])), t)


class _Fc:
    """An FC that does what it is told, seen through its heartbeats."""

    def __init__(self, armed=False):
        self.armed, self.mode = armed, "POSCTL"

    def apply(self, actions):
        for name in actions.commands:
            if name == "arm":
                self.armed = True
            elif name == "start_offboard" and self.armed:
                self.mode = "OFFBOARD"
            elif name in ("land", "hold"):
                self.mode = "AUTO.LAND" if name == "land" else "AUTO.LOITER"

    def heartbeat(self, t):
        return FcStatus(t, self.armed, self.mode, 0, 0)


def _run(core, fc, t_end, dt=0.01, heartbeats=True, t0=0.0):
    out, t = [], t0
    while t < t_end:
        _sensors(core, t)
        if heartbeats:
            core.ingest(fc.heartbeat(t), t)
        a = core.tick(t, TRUTH)
        fc.apply(a)
        out.append(a)
        t += dt
    return out, t


def test_a_disarmed_vehicle_is_armed_taken_off_and_flown_through_actions_alone():
    core, fc = _core(), _Fc()
    actions, _ = _run(core, fc, 5.0)
    kinds = [a.event.kind for a in actions if a.event is not None]
    assert kinds[:5] == ["aligning", "ready", "arming", "takeoff", "flying"]
    arming = [a for a in actions if a.phase == Phase.ARMING]
    assert all(a.setpoint is not None and a.setpoint.command is None and a.setpoint.thrust_normalized == 0.0
               for a in arming)  # the idle stream
    assert any("arm" in a.commands for a in arming) and any("start_offboard" in a.commands for a in arming)
    flown = [a for a in actions if a.phase in (Phase.TAKEOFF, Phase.FLYING)]
    assert flown and all(a.setpoint is not None and a.setpoint.command is not None for a in flown)


def test_no_heartbeat_yet_then_armed_is_refused_and_nothing_is_ever_commanded():
    core, fc = _core(), _Fc(armed=True)
    early, t = _run(core, fc, 1.0, heartbeats=False)
    assert all(a.phase == Phase.WAITING for a in early)
    late, _ = _run(core, fc, 3.0, t0=t)
    assert core.phase == Phase.FAILSAFE and "already armed" in core.director.failsafe_reason
    assert not any(a.commands or a.setpoint for a in early + late)


def test_heartbeats_stopping_in_flight_hand_the_vehicle_to_the_fc():
    core, fc = _core(timeout=0.5), _Fc()
    actions, t = _run(core, fc, 3.0)
    assert core.phase in (Phase.TAKEOFF, Phase.FLYING)
    later, _ = _run(core, fc, t + 1.0, heartbeats=False, t0=t)
    [fail] = [a for a in later if a.event is not None and a.event.kind == "failsafe"]
    assert fail.event.detail == {"reason": "FC link lost", "action": "fc"}
    assert fail.t - t == pytest.approx(0.5, abs=0.02)
    assert not any(a.setpoint for a in later if a.t >= fail.t)


def test_the_take_off_tick_is_planned_ahead():
    """The take-off and its reference table are built when the vehicle becomes ready on the
    ground; the take-off tick reuses them."""
    core, fc = _core(), _Fc()
    actions, _ = _run(core, fc, 0.1)
    assert core.phase in (Phase.READY, Phase.ARMING) and core.director.flight is not None
    planned = core.director.flight
    _run(core, fc, 3.0, t0=0.1)
    assert core.director.flight is planned
