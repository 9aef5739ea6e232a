"""The flight state machine: when the service may fly, what it flies, and when it stops.

    WAITING ─► ALIGNING ─► READY ─► ARMING ─► TAKEOFF ─► FLYING ─► HOVERING ─► LANDING ─► DONE
                                       │          └──────────┴────────┴─► FAILSAFE (hold | land | fc)

``FlightDirector.step`` is a pure decision function of what the service observes at a tick
(``Observation``): it returns the new phase, what to send (a trajectory to track, or
nothing) and the FC commands to issue. It never touches a link, so every transition and
every failsafe is unit-testable without threads or sockets.
The in-flight rules are the pure function ``check_flight``. The director is driven by the
companion core (``companion.core``) on the vehicle, in lockstep and in replay alike, so a
fault flown in lockstep fails safe as the service would.

Failsafes hand control back to the FC and never resume: once in FAILSAFE the service sends
no setpoint again until it is restarted, and a service started while the vehicle is
already armed refuses to fly (the FC's offboard-loss failsafe owns that vehicle).
- ``hold`` (FC position hold on its own estimator): GNSS stale or RTK lost — the FC's
  GNSS-aided hold is better than anything we can do without ours.
- ``land``: IMU stale, estimator divergence, tracking far off the reference, persistent
  solver trouble — our state or our commands cannot be trusted.
- ``fc``: FC link lost or the FC left offboard by itself (RC takeover, its own failsafe),
  or it refused to arm / enter offboard: there is nothing to command; the FC's own logic
  flies.
"""
from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field

import numpy as np

from estimator import FixQuality, NavState
from estimator import quaternion as quat
from offboard import (
    ChainedTrajectory, PolynomialTrajectory, PositionTable, TimeAllocation, Trajectory, climb_settle_fly,
    min_snap_coefficients, plan_min_snap,
)


class Phase(enum.Enum):
    WAITING = "waiting"          # for FC heartbeat, IMU, GNSS fix, magnetometer
    ALIGNING = "aligning"        # estimator aligning at rest / heading converging
    READY = "ready"              # aligned, waiting for the start (auto or RC)
    ARMING = "arming"            # streaming idle setpoints, arming, entering offboard
    TAKEOFF = "takeoff"          # climbing to the trajectory start and settling
    FLYING = "flying"            # the trajectory
    HOVERING = "hovering"        # holding the trajectory's end
    LANDING = "landing"          # FC landing, waiting for disarm
    DONE = "done"
    FAILSAFE = "failsafe"


FLYING_PHASES = (Phase.TAKEOFF, Phase.FLYING, Phase.HOVERING)

# The take-off is planned from where the vehicle was when it became ready; moved farther
# than this before it takes off, it is planned again from where it is.
REPLAN_DISTANCE_M = 0.25

# GGA's fix-quality codes are not ordered by accuracy (4 fixed, 5 float): rank them.
FIX_RANK = {"none": 0, "single": 1, "dgps": 2, "rtk_float": 3, "rtk_fixed": 4}
_RANK_OF_QUALITY = {FixQuality.SINGLE: 1, FixQuality.DGPS: 2, FixQuality.PPS: 2, FixQuality.RTK_FLOAT: 3,
                    FixQuality.RTK_FIXED: 4}


def fix_rank(quality: int | None) -> int:
    """Accuracy rank (``FIX_RANK`` values) of a GGA fix-quality code; 0 for none/unknown."""
    return _RANK_OF_QUALITY.get(quality, 0) if quality is not None else 0


@dataclass(frozen=True)
class MissionConfig:
    """What to fly and how a flight starts and ends."""

    trajectory: str = "race"
    mode: int = field(default=1, metadata={"range": (1, 3)})
    # "auto": the service arms and enters offboard itself once ready (SITL, a tethered
    # test); "rc": it streams idle setpoints and flies when the safety pilot arms and
    # switches the FC to offboard.
    start: str = field(default="rc", metadata={"choices": ("auto", "rc")})
    ready_heading_sigma_deg: float = field(default=2.0, metadata={"range": (0.1, 30.0), "unit": "deg"})
    # Ready anyway after this long aligning with an estimate and the start fix, whatever the
    # heading σ (the event says which). None: wait for the σ (the vehicle). Experiments set
    # it, as an impatient operator would, so that a noisy sensor case still flies.
    ready_timeout_s: float | None = field(default=None, metadata={"range": (0.0, 3600.0), "unit": "s"})
    min_start_fix: str = field(default="rtk_fixed", metadata={"choices": tuple(FIX_RANK)})
    takeoff_speed: float = field(default=1.0, metadata={"range": (0.1, 5.0), "unit": "m/s"})
    takeoff_accel: float = field(default=1.5, metadata={"range": (0.1, 10.0), "unit": "m/s^2"})
    # The take-off turns from the vehicle's heading to the trajectory's at most this fast.
    takeoff_yaw_rate_deg: float = field(default=45.0, metadata={"range": (1.0, 360.0), "unit": "deg/s"})
    settle_s: float = field(default=2.0, metadata={"range": (0.0, 30.0), "unit": "s"})
    hover_after_s: float = field(default=2.0, metadata={"range": (0.0, 60.0), "unit": "s"})
    arming_timeout_s: float = field(default=10.0, metadata={"range": (1.0, 120.0), "unit": "s"})
    # Offboard is refused until setpoints have streamed this long (PX4's entry rule).
    stream_before_offboard_s: float = field(default=1.2, metadata={"range": (0.0, 10.0), "unit": "s"})
    command_retry_s: float = field(default=1.0, metadata={"range": (0.1, 10.0), "unit": "s"})


@dataclass(frozen=True)
class FailsafeConfig:
    imu_timeout_s: float = field(default=0.1, metadata={"range": (0.005, 2.0), "unit": "s"})
    gnss_timeout_s: float = field(default=1.5, metadata={"range": (0.1, 10.0), "unit": "s"})
    # In flight RTK may degrade to float (R follows the receiver's σ); below this it holds.
    min_flight_fix: str = field(default="rtk_float", metadata={"choices": tuple(FIX_RANK)})
    degraded_fix_s: float = field(default=1.0, metadata={"range": (0.0, 30.0), "unit": "s"})
    position_sigma_max_m: float = field(default=0.5, metadata={"range": (0.01, 100.0), "unit": "m"})
    tracking_error_max_m: float = field(default=2.0, metadata={"range": (0.1, 100.0), "unit": "m"})
    # Consecutive control ticks flown on the fallback controller before giving up.
    fallback_ticks_max: int = field(default=50, metadata={"range": (1, 100000)})


@dataclass(frozen=True, slots=True)
class Observation:
    """What the service knows at tick time ``t`` (process clock)."""

    t: float
    fc_connected: bool
    # None until a heartbeat has told the FC's armed state: "not known" must never read
    # as "disarmed" (a vehicle armed before the service started would then be flown).
    fc_armed: bool | None
    fc_offboard: bool
    last_imu_t: float | None
    last_gnss_t: float | None
    gnss_fix: int | None          # GGA quality code of the latest fix
    mag_seen: bool
    state: NavState | None
    consecutive_fallbacks: int = 0


@dataclass(frozen=True, slots=True)
class Decision:
    """The phase after this tick; ``track`` (trajectory, trajectory time) to command, or
    None; ``idle``: stream zero-rate, zero-thrust setpoints; FC ``commands`` to send
    (names of ``FcLink`` methods); ``event``: (kind, detail) when something changed."""

    phase: Phase
    track: tuple[Trajectory, float] | None = None
    idle: bool = False
    commands: tuple[str, ...] = ()
    event: tuple[str, dict] | None = None


# Peak rate of the rest-to-rest minimum-snap step over one segment: 35/16 of its mean rate.
_MIN_SNAP_PEAK_RATE = 35.0 / 16.0


def takeoff_trajectory(ground: np.ndarray, start: np.ndarray, yaw: float, config: MissionConfig,
                       yaw_from: float | None = None) -> Trajectory:
    """Rest-to-rest climb from ``ground`` (3,) ENU to ``start`` (3,), ending at ``yaw``.

    ``yaw_from``: the vehicle's heading on the ground; the climb turns from it to ``yaw``
    the short way round, smoothly (minimum snap, rest to rest) and no faster than
    ``takeoff_yaw_rate_deg`` (the climb is slowed if the turn needs longer): never a yaw
    step in the reference. None holds ``yaw`` throughout."""
    alloc = TimeAllocation(v_max=config.takeoff_speed, a_max=config.takeoff_accel)
    climb = plan_min_snap(np.array([ground, start]), alloc, yaw=yaw, name="takeoff")
    if yaw_from is None:
        return climb
    turn = float(quat.wrap_angle(yaw - yaw_from))
    T = max(climb.duration, _MIN_SNAP_PEAK_RATE * abs(turn) / math.radians(config.takeoff_yaw_rate_deg))
    durations = np.array([T])
    spline = lambda w: dataclasses.replace(climb.position, coeffs=min_snap_coefficients(w, durations),  # noqa: E731
                                           durations=durations)
    position = spline(np.array([ground, start]))
    # From the heading equivalent to the vehicle's that ends exactly at ``yaw``.
    heading = spline(np.array([[yaw - turn], [yaw]]))
    traj = PolynomialTrajectory(position, heading, name="takeoff")
    traj.gravity = climb.gravity
    return traj


class FlightDirector:
    """Phases and failsafes for one flight of ``trajectory`` (see the module docstring)."""

    def __init__(self, trajectory: Trajectory, mission: MissionConfig, failsafe: FailsafeConfig):
        self.trajectory = trajectory
        self.mission = mission
        self.failsafe = failsafe
        self.phase = Phase.WAITING
        self.phase_t = 0.0
        self.trajectory_t0: float | None = None
        self.failsafe_reason: str | None = None
        self.takeoff: Trajectory | None = None
        # Take-off, settle and the trajectory as one, on one clock from the take-off.
        self.flight: ChainedTrajectory | None = None
        self._flight_t0 = 0.0
        self._stream_t0: float | None = None
        self._last_command_t = -math.inf
        self._degraded_since: float | None = None
        self._seen_disarmed = False
        self._reference: PositionTable | None = None
        self._planned_ground = np.zeros(3)

    def _to(self, t: float, phase: Phase, reason: str, **detail) -> Decision:
        self.phase, self.phase_t = phase, t
        return Decision(phase, event=(phase.value, {"reason": reason, **detail}))

    def _fail(self, t: float, action: str, reason: str) -> Decision:
        self.failsafe_reason = reason
        self._to(t, Phase.FAILSAFE, reason, action=action)
        commands = {"hold": ("hold",), "land": ("land",), "fc": ()}[action]
        return Decision(Phase.FAILSAFE, commands=commands, event=("failsafe", {"reason": reason, "action": action}))

    def refuse(self, t: float, reason: str) -> None:
        """Never fly in this run (a condition found at start-up)."""
        self._fail(t, "fc", reason)

    def _retry(self, t: float) -> bool:
        if t - self._last_command_t >= self.mission.command_retry_s:
            self._last_command_t = t
            return True
        return False

    def step(self, o: Observation) -> Decision:
        t, m = o.t, self.mission
        if o.fc_armed is False:
            self._seen_disarmed = True
        if self.phase in FLYING_PHASES:
            failure = self._check_flight(o)
            if failure is not None:
                return self._fail(t, *failure)
        if self.phase == Phase.WAITING:
            if o.fc_armed and not self._seen_disarmed:
                return self._fail(t, "fc", "vehicle already armed when the service started")
            sensors = (o.fc_connected and o.fc_armed is False and o.last_imu_t is not None and o.last_gnss_t is not None and o.mag_seen)
            return self._to(t, Phase.ALIGNING, "sensors present") if sensors else Decision(self.phase)
        if self.phase == Phase.ALIGNING:
            s = o.state
            if s is not None and fix_rank(o.gnss_fix) >= FIX_RANK[m.min_start_fix]:
                converged = s.heading_sigma <= math.radians(m.ready_heading_sigma_deg)
                if converged or (m.ready_timeout_s is not None and t - self.phase_t >= m.ready_timeout_s):
                    self._plan(s)
                    return self._to(t, Phase.READY, "aligned" if converged else "alignment timeout",
                                    heading_sigma_deg=math.degrees(s.heading_sigma))
            return Decision(self.phase)
        if self.phase == Phase.READY:
            if m.start == "auto":
                self._stream_t0 = t
                return dataclasses.replace(self._to(t, Phase.ARMING, "auto start"), idle=True)
            if o.fc_armed and o.fc_offboard:
                return self._start_takeoff(o, "pilot switched to offboard")
            return Decision(self.phase, idle=True)
        if self.phase == Phase.ARMING:
            if o.fc_armed and o.fc_offboard:
                return self._start_takeoff(o, "armed in offboard")
            if t - self.phase_t > m.arming_timeout_s:
                d = self._fail(t, "fc", "FC refused to arm or to enter offboard")
                return dataclasses.replace(d, commands=("disarm",) if o.fc_armed else ())
            commands: tuple[str, ...] = ()
            if t - self._stream_t0 >= m.stream_before_offboard_s and self._retry(t):
                commands = ("start_offboard",) if o.fc_armed else ("arm",)
            return Decision(self.phase, idle=True, commands=commands)
        if self.phase in FLYING_PHASES:
            tau = t - self._flight_t0
            event = None
            if self.phase == Phase.TAKEOFF and t >= self.trajectory_t0:
                event = self._to(t, Phase.FLYING, "at the start", t0=self.trajectory_t0).event
            elif self.phase == Phase.FLYING and tau >= self.flight.duration:
                event = self._to(t, Phase.HOVERING, "trajectory complete").event
            elif self.phase == Phase.HOVERING and t - self.phase_t >= m.hover_after_s:
                d = self._to(t, Phase.LANDING, "hovered")
                return Decision(Phase.LANDING, commands=("land",), event=d.event)
            return Decision(self.phase, track=(self.flight, tau), event=event)
        if self.phase == Phase.LANDING:
            if not o.fc_armed:
                return self._to(t, Phase.DONE, "disarmed")
            return Decision(self.phase, commands=("land",) if self._retry(t) else ())
        return Decision(self.phase)

    def _plan(self, s: NavState) -> None:
        """The take-off from the vehicle's state ``s`` on the ground (position, heading), the
        whole flight as one reference and its position table: built once the vehicle is
        ready, so that the take-off tick only starts the clock (planning and the table cost
        ~130 ms, a dozen ticks)."""
        start = self.trajectory.sample(0.0)
        heading = float(quat.to_euler(np.asarray(s.q, dtype=float))[2])
        self.takeoff = takeoff_trajectory(s.p, start.p[0], float(start.yaw[0]), self.mission, yaw_from=heading)
        self.flight = climb_settle_fly(self.takeoff, self.mission.settle_s, self.trajectory)
        self._reference = PositionTable(self.flight)
        self._planned_ground = np.array(s.p, dtype=float)

    def _start_takeoff(self, o: Observation, reason: str) -> Decision:
        replanned = float(np.linalg.norm(o.state.p - self._planned_ground)) > REPLAN_DISTANCE_M
        if replanned:  # carried elsewhere after it was ready (RC start): plan again, in this tick
            self._plan(o.state)
        self._flight_t0 = o.t
        # Exact, not the first tick after it: tracking is scored on this clock.
        self.trajectory_t0 = o.t + self.flight.start_of(2)
        d = self._to(o.t, Phase.TAKEOFF, reason, takeoff_s=self.takeoff.duration, replanned=replanned)
        return Decision(Phase.TAKEOFF, track=(self.flight, 0.0), event=d.event)

    def _check_flight(self, o: Observation) -> tuple[str, str] | None:
        failure, self._degraded_since = check_flight(o, self.failsafe, self._reference_position(o.t),
                                                     self._degraded_since)
        return failure

    def _reference_position(self, t: float) -> np.ndarray:
        return self._reference(t - self._flight_t0)


def check_flight(o: Observation, config: FailsafeConfig, reference_position: np.ndarray,
                 degraded_since: float | None) -> tuple[tuple[str, str] | None, float | None]:
    """The in-flight failsafe rules, first match wins: FC link lost or FC out of offboard →
    ``fc``; IMU stale, no or non-finite estimate, position σ above ``position_sigma_max_m``
    → ``land``; GNSS stale → ``hold``; fix rank below ``min_flight_fix`` for
    ``degraded_fix_s`` → ``hold``; more than ``fallback_ticks_max`` consecutive fallback
    ticks, estimate farther than ``tracking_error_max_m`` from ``reference_position`` (3,)
    ENU → ``land``.

    Pure: the degraded-fix timer is passed in and out. Returns ``(failure, degraded_since)``
    with failure = (action, reason) or None; ``degraded_since`` is the tick time at which
    the fix rank first fell below the minimum (None while it is good), returned unchanged
    when a rule before the fix check fired.
    """
    t = o.t
    if not o.fc_connected:
        return ("fc", "FC link lost"), degraded_since
    if not (o.fc_armed and o.fc_offboard):
        return ("fc", "FC left offboard"), degraded_since
    if o.last_imu_t is None or t - o.last_imu_t > config.imu_timeout_s:
        return ("land", "IMU stale"), degraded_since
    s = o.state
    if s is None or not (np.all(np.isfinite(s.p)) and np.all(np.isfinite(s.q))):
        return ("land", "no estimate"), degraded_since
    if s.covariance is not None and math.sqrt(float(np.max(np.diag(s.covariance)[:3]))) > config.position_sigma_max_m:
        return ("land", "estimator diverged"), degraded_since
    if o.last_gnss_t is None or t - o.last_gnss_t > config.gnss_timeout_s:
        return ("hold", "GNSS stale"), degraded_since
    if fix_rank(o.gnss_fix) < FIX_RANK[config.min_flight_fix]:
        degraded_since = t if degraded_since is None else degraded_since
        if t - degraded_since >= config.degraded_fix_s:
            return ("hold", "RTK lost"), degraded_since
    else:
        degraded_since = None
    if o.consecutive_fallbacks > config.fallback_ticks_max:
        return ("land", "controller on fallback too long"), degraded_since
    if float(np.linalg.norm(s.p - reference_position)) > config.tracking_error_max_m:
        return ("land", "tracking error too large"), degraded_since
    return None, degraded_since
