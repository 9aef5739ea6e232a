"""What PX4's commander adds to the FC model in the virtual vehicle: PX4 modes, events,
arming checks, auto-disarm (COM_DISARM_LAND / COM_DISARM_PRFLT), take-off to an altitude,
faults scheduled from the first arming. A mixin of ``VirtualVehicle``."""
from __future__ import annotations

import math

import numpy as np

from .fc import SP_VZ, FcMode
from .virtual_config import DeviceFault
from .virtual_mavlink import Px4AutoMode, Px4MainMode
from .world import P, Q

_TAKEOFF_GAIN = 2.0  # 1/s, climb rate per metre still to go (below the FC's vz loop, 4/s)
_TAKEOFF_TOLERANCE = 0.05  # m


class CommanderMixin:
    """FC supervision, run once per loop iteration (``_supervise``)."""

    def _px4_mode(self) -> tuple[int, int]:
        mode = self.sim.fc.mode
        if mode == FcMode.OFFBOARD:
            return Px4MainMode.OFFBOARD, 0
        if mode == FcMode.LAND:
            return Px4MainMode.AUTO, Px4AutoMode.LAND
        if self._takeoff_z is not None:
            return Px4MainMode.AUTO, Px4AutoMode.TAKEOFF
        return Px4MainMode.AUTO, Px4AutoMode.LOITER

    def _event(self, kind: str, **detail) -> None:
        self.events.append({"t": self._t0 + self.sim.t if self._t0 is not None else None,
                            "sim_t": self.sim.t, "event": kind, **detail})

    def _disarm(self, reason: str, force: bool = False) -> bool:
        if not self.sim.fc.disarm(force=force):
            return False
        self._disarm_reason = reason
        return True

    def _supervise(self) -> None:
        """Events and what PX4's commander adds to the FC model: auto-disarm, take-off."""
        sim, fc, cfg = self.sim, self.sim.fc, self.config
        t = sim.t
        if sim.crashed and not self._crashed:
            self._crashed = True
            self._event("crash", position=sim.world.state[P].tolist())
            self._disarm("crash", force=True)
        on_ground = sim.world.on_ground
        if fc.armed:
            if not on_ground:
                self._airborne = True
                self._landed_since = None
            elif self._landed_since is None:
                self._landed_since = t
            if self._airborne and on_ground and cfg.disarm_land_s > 0 and t - self._landed_since >= cfg.disarm_land_s:
                self._disarm("landed")
            elif not self._airborne and cfg.disarm_preflight_s > 0 and t - self._armed_at >= cfg.disarm_preflight_s:
                self._disarm("no takeoff")
        if self._takeoff_z is not None:
            # PX4's position controller slows down into the take-off altitude; here a
            # proportional climb rate for the FC's vertical-speed loop, then hold.
            remaining = self._takeoff_z - sim.world.state[2]
            if fc.mode != FcMode.HOLD or not fc.armed:
                self._takeoff_z = None
            elif remaining < _TAKEOFF_TOLERANCE:
                fc.setpoint[SP_VZ] = 0.0
                self._takeoff_z = None
            else:
                fc.setpoint[SP_VZ] = min(cfg.takeoff_speed, _TAKEOFF_GAIN * remaining)
        if fc.armed != self._armed:
            self._armed = fc.armed
            if fc.armed:
                self._event("arm")
            else:
                # The FC disarms by itself at touchdown in LAND.
                self._event("disarm", reason=self._disarm_reason or "touchdown")
            self._disarm_reason = None
        if fc.failsafe and not self._failsafe:
            self._event("failsafe", cause="offboard setpoints lost")
        self._failsafe = fc.failsafe
        mode = self._px4_mode()
        if mode != self._mode:
            self._mode = mode
            self._event("mode", main=Px4MainMode(mode[0]).name, sub=Px4AutoMode(mode[1]).name if mode[1] else "")

    def _arming_refusal(self) -> str | None:
        sim = self.sim
        if sim.crashed:
            return "crashed"
        if not sim.world.on_ground:
            return "not landed"
        _, x, y, _ = sim.world.state[Q]
        if 1.0 - 2.0 * (x * x + y * y) < math.cos(self.config.arm_max_tilt):
            return "not level"
        if sim.t < self.config.arm_ready_s:
            return "sensors not ready"
        return None

    def _schedule(self, faults: list[DeviceFault], t0: float) -> None:
        self._faults = sorted(self._faults + [(t0 + f.at_s, "unplug", f.device) for f in faults]
                              + [(t0 + f.at_s + f.duration_s, "replug", f.device) for f in faults])

    def _arm(self) -> None:
        sim = self.sim
        sim.fc.arm()
        self._schedule(self._faults_after_arm, sim.t)
        self._faults_after_arm = []
        self._armed_at = sim.t
        self._airborne = False
        self._landed_since = None
        # PX4 sets home where it arms.
        self._home_p = sim.world.state[P].copy()
        self._home_lla = self._frame.to_geodetic(self._home_p)

    def _start_takeoff(self, altitude_amsl: float) -> None:
        """Climb at ``takeoff_speed`` in hold to the altitude (AMSL m, NaN: MIS_TAKEOFF_ALT
        above home), then hold."""
        if math.isfinite(altitude_amsl):
            target = float(self._frame.to_enu(np.array([self._home_lla[0], self._home_lla[1], altitude_amsl]))[2])
        else:
            target = float(self._home_p[2]) + self.config.takeoff_altitude
        # The FC's hold mode tracks the vertical speed in SP_VZ (its LAND uses the same
        # input); ``_supervise`` sets it until the altitude is reached.
        self.sim.fc.request_hold()
        self._takeoff_z = target
