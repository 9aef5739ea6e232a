"""Incoming MAVLink of the virtual vehicle, as PX4's MAVLink receiver and commander answer
it: setpoints, COMMAND_LONG / COMMAND_INT (each acknowledged; DO_SET_MODE twice, as PX4
does), read-only parameters, PING and TIMESYNC. A mixin of ``VirtualVehicle``: the
methods use its simulation, links, counters and events."""
from __future__ import annotations

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .fc import FcMode
from .virtual_mavlink import MavlinkInstance, Px4AutoMode, Px4MainMode

FORCE_MAGIC = 21196
"""param2 of ARM_DISARM that skips the checks (PX4's forced arm / disarm)."""


def _int(value: float, default: int = -1) -> int:
    """A command parameter as an integer (clients send NaN for "unused")."""
    return int(value) if math.isfinite(value) else default


def _as_param_float(value: float, param_type: int) -> float:
    """PARAM_VALUE's float field: PX4 sends integers byte-wise (the int32's bits)."""
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


class CommandsMixin:
    """Handlers of what arrives on a link (``_handle``)."""

    def _handle(self, link: MavlinkInstance, msg) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.config.system_id):
            return
        if kind == "SET_ATTITUDE_TARGET":
            self._on_attitude_target(msg)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_component not in (0, self.config.component_id):
                return
            if kind == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
            self._command(link, msg, msg.command, params)
        elif kind == "PARAM_REQUEST_LIST":
            for i in range(len(self._params)):
                link.queue(self._param_value(i))
        elif kind == "PARAM_REQUEST_READ":
            index = msg.param_index if msg.param_index >= 0 else self._param_index(msg.param_id)
            if index is not None and 0 <= index < len(self._params):
                link.queue(self._param_value(index))
        elif kind == "PARAM_SET":
            # Read-only: answering with the unchanged value is how a refused set looks.
            index = self._param_index(msg.param_id)
            if index is not None:
                link.queue(self._param_value(index))
        elif kind == "PING":
            # A ping request (no target) is answered with the same time and sequence.
            if msg.target_system == 0 and msg.target_component == 0:
                link.queue(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))
        elif kind == "TIMESYNC":
            self._timesync.handle(link, msg, self._clock() - self._t0)
        elif kind != "HEARTBEAT":
            ignored = self.counters["messages_ignored"]
            ignored[kind] = ignored.get(kind, 0) + 1

    def _on_attitude_target(self, msg) -> None:
        mask = msg.type_mask
        rate_bits = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
        if mask & rate_bits:
            # Only the rate loop is modelled: attitude-only setpoints cannot be flown.
            self.counters["setpoints_unsupported"] += 1
            return
        self.counters["setpoints"] += 1
        self.sim.set_setpoint(np.array([msg.body_roll_rate, -msg.body_pitch_rate, -msg.body_yaw_rate]), msg.thrust)

    def _command(self, link: MavlinkInstance, msg, command: int, p: tuple) -> None:
        handler = self._command_handlers.get(command)
        followups: list = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
            bucket = self.counters["commands_unsupported"]
        else:
            result, followups = handler(self, link, p)
            bucket = self.counters["commands"]
            if result != mavlink.MAV_RESULT_ACCEPTED:
                rejected = self.counters["commands_rejected"]
                rejected[command] = rejected.get(command, 0) + 1
        bucket[command] = bucket.get(command, 0) + 1
        acks = (mavlink.MAV_RESULT_ACCEPTED, result) if command == mavlink.MAV_CMD_DO_SET_MODE else (result,)
        for ack in acks:
            link.queue(mavlink.MAVLink_command_ack_message(command, ack, 0, 0, msg.get_srcSystem(),
                                                           msg.get_srcComponent()))
        for followup in followups:
            link.queue(followup)

    def _cmd_arm_disarm(self, link, p) -> tuple[int, list]:
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self.sim.fc.armed:
                return mavlink.MAV_RESULT_ACCEPTED, []
            refusal = None if force else self._arming_refusal()
            if refusal is not None:
                self._event("arm_refused", reason=refusal)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
            self._arm()
            return mavlink.MAV_RESULT_ACCEPTED, []
        if p[0] == 0.0:
            if not self.sim.fc.armed or self._disarm("forced" if force else "command", force=force):
                return mavlink.MAV_RESULT_ACCEPTED, []
            self._event("disarm_refused", reason="in air")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        return mavlink.MAV_RESULT_DENIED, []

    def _cmd_set_mode(self, link, p) -> tuple[int, list]:
        if not _int(p[0], 0) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED, []
        main, sub = _int(p[1]), _int(p[2], 0)
        fc = self.sim.fc
        ok = False
        if main == Px4MainMode.OFFBOARD:
            ok = fc.request_offboard()
        elif main == Px4MainMode.AUTO and sub == Px4AutoMode.LOITER:
            ok = fc.request_hold()
        elif main == Px4MainMode.AUTO and sub == Px4AutoMode.LAND:
            ok = fc.request_land()
        elif main == Px4MainMode.AUTO and sub == Px4AutoMode.TAKEOFF and fc.armed:
            self._start_takeoff(math.nan)
            ok = True
        # Manual modes need RC (none here), mission/RTL are not modelled: refused like
        # a PX4 transition that is not allowed.
        if not ok:
            self._event("mode_refused", main=main, sub=sub)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_land(self, link, p) -> tuple[int, list]:
        # PX4 accepts every NAV_LAND, armed or not, and logs "Landing at current position"
        # for each; a repeat while landing changes nothing (the FC's failsafe flag stays).
        repeat = self.sim.fc.mode == FcMode.LAND
        if not repeat:
            self.sim.fc.request_land()
        self._event("land_command", repeat=repeat)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_takeoff(self, link, p) -> tuple[int, list]:
        if not self.sim.fc.armed:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        self._start_takeoff(p[6])
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_set_interval(self, link, p) -> tuple[int, list]:
        ok = math.isfinite(p[1]) and link.set_interval(_int(p[0]), p[1])
        self._state_due = 0.0
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED), []

    def _cmd_get_interval(self, link, p) -> tuple[int, list]:
        msg_id = _int(p[0])
        if msg_id < 0:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [mavlink.MAVLink_message_interval_message(msg_id, link.interval_us(msg_id))]

    def _cmd_request_message(self, link, p) -> tuple[int, list]:
        msg_id = _int(p[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]
        build = dict(self._state_streams).get(msg_id)
        if build is None:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [build()]

    def _cmd_capabilities(self, link, p) -> tuple[int, list]:
        return mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]

    _command_handlers = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_NAV_LAND: _cmd_land,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
    }

    # ---------------------------------------------------------- parameters

    def _parameters(self) -> list[tuple[str, float, int]]:
        """The read-only parameters a client may look at: (name, value, MAV_PARAM_TYPE)."""
        real, int32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        c, fc = self.config, self.sim_config.fc
        return [
            ("COM_DISARM_LAND", c.disarm_land_s, real),
            ("COM_DISARM_PRFLT", c.disarm_preflight_s, real),
            ("COM_OF_LOSS_T", fc.offboard_loss_timeout, real),
            ("MAV_COMP_ID", c.component_id, int32),
            ("MAV_SYS_ID", c.system_id, int32),
            ("MIS_TAKEOFF_ALT", c.takeoff_altitude, real),
            ("MPC_LAND_SPEED", fc.land_speed, real),
            ("MPC_TKO_SPEED", c.takeoff_speed, real),
        ]

    def _param_index(self, name: str) -> int | None:
        for i, (n, _, _) in enumerate(self._params):
            if n == name:
                return i
        return None

    def _param_value(self, i: int):
        name, value, kind = self._params[i]
        return mavlink.MAVLink_param_value_message(name.encode(), _as_param_float(value, kind), kind,
                                                   len(self._params), i)
