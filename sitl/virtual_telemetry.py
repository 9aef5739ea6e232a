"""Outgoing MAVLink of the virtual vehicle: measurements turned into HIGHRES_IMU,
ATTITUDE_QUATERNION and ATTITUDE when they arrive, and the state streams (HEARTBEAT,
SYS_STATUS, EXTENDED_SYS_STATE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, HOME_POSITION,
SYSTEM_TIME, AUTOPILOT_VERSION on request) on each link's schedule, NED/FRD. A mixin of
``VirtualVehicle``."""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from estimator import AttitudeSample, ImuSample
from links import px4_custom_mode
from links.frames import enu_to_ned, q_enu_flu_to_ned_frd

from .fc import FcMode
from .world import P, Q, V


class TelemetryMixin:
    """Message builders and the per-link stream scheduling."""

    def _on_imu(self, arrival: float, m: ImuSample) -> None:
        g, a = m.gyro, m.accel
        self._gyro_frd = (float(g[0]), -float(g[1]), -float(g[2]))
        msg = None
        tolerance = 0.5 / self._imu_rate
        for link in self._links:
            if link.due(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, m.t, tolerance):
                if msg is None:
                    gx, gy, gz = self._gyro_frd
                    msg = mavlink.MAVLink_highres_imu_message(
                        int(round(m.t * 1e6)), float(a[0]), -float(a[1]), -float(a[2]), gx, gy, gz,
                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0b111111, 0,
                    )
                link.queue(msg)
        if msg is not None:
            self._imu_arrivals.append(arrival)

    def _on_attitude(self, m: AttitudeSample) -> None:
        """The FC's attitude estimate as ATTITUDE_QUATERNION and ATTITUDE (Euler ZYX), NED/FRD,
        with the latest gyro sample as the rates."""
        tolerance = 0.5 / self.sim_config.attitude.rate_hz
        q = None
        for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE):
            msg = None
            for link in self._links:
                if link.due(msg_id, m.t, tolerance):
                    if msg is None:
                        if q is None:
                            q = q_enu_flu_to_ned_frd(m.q)
                            q = -q if q[0] < 0.0 else q
                        msg = self._attitude_message(msg_id, int(m.t * 1e3), q)
                    link.queue(msg)

    def _attitude_message(self, msg_id: int, boot_ms: int, q: np.ndarray):
        w, x, y, z = (float(v) for v in q)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mavlink.MAVLink_attitude_quaternion_message(boot_ms, w, x, y, z, *self._gyro_frd)
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return mavlink.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, *self._gyro_frd)

    def _stream_state(self) -> None:
        t = self.sim.t
        if t < self._state_due:
            return
        for msg_id, build in self._state_streams:
            msg = None
            for link in self._links:
                if link.due(msg_id, t):
                    if msg is None:
                        msg = build()
                    link.queue(msg)
        self._state_due = min(link.next_due(self._state_ids) for link in self._links)

    # ---------------------------------------------------------- outgoing state

    def _boot_ms(self) -> int:
        return int(self.sim.t * 1e3)

    def _heartbeat(self):
        fc = self.sim.fc
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        if fc.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self._crashed:
            state = mavlink.MAV_STATE_EMERGENCY
        elif fc.failsafe:
            state = mavlink.MAV_STATE_CRITICAL
        else:
            state = mavlink.MAV_STATE_ACTIVE if fc.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                 px4_custom_mode(*self._px4_mode()), state, 3)

    def _sys_status(self):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                   | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        health = sensors
        if self.sim.t < self.config.arm_ready_s:
            health &= ~mavlink.MAV_SYS_STATUS_AHRS
        if self._arming_refusal() is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        # No battery is simulated: voltage/current/remaining "not sent" (UINT16_MAX, -1, -1).
        return mavlink.MAVLink_sys_status_message(sensors, sensors, health, self._load_permille, 65535, -1, -1,
                                                  0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self):
        sim = self.sim
        if sim.world.on_ground:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif sim.fc.mode == FcMode.LAND:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        elif self._takeoff_z is not None:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def _local_position(self):
        x = self.sim.world.state
        n, e, d = enu_to_ned(x[P])
        vn, ve, vd = enu_to_ned(x[V])
        return mavlink.MAVLink_local_position_ned_message(self._boot_ms(), n, e, d, vn, ve, vd)

    def _global_position(self):
        x = self.sim.world.state
        lat, lon, h = self._frame.to_geodetic(x[P])
        vn, ve, vd = enu_to_ned(x[V])
        w, qx, qy, qz = q_enu_flu_to_ned_frd(x[Q])
        yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms(), int(round(math.degrees(lat) * 1e7)), int(round(math.degrees(lon) * 1e7)),
            int(round(h * 1e3)), int(round((x[2] - self._home_p[2]) * 1e3)),
            int(round(vn * 100.0)), int(round(ve * 100.0)), int(round(vd * 100.0)), hdg,
        )

    def _home_position(self):
        lat, lon, h = self._home_lla
        n, e, d = enu_to_ned(self._home_p)
        return mavlink.MAVLink_home_position_message(
            int(round(math.degrees(lat) * 1e7)), int(round(math.degrees(lon) * 1e7)), int(round(h * 1e3)),
            n, e, d, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(self.sim.t * 1e6),
        )

    def _system_time(self):
        return mavlink.MAVLink_system_time_message(int((self.config.utc_epoch_s + self.sim.t) * 1e6), self._boot_ms())

    def _autopilot_version(self):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        # PX4's version word: major, minor, patch, type (255 = release).
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255
        uid = (0x5349544C << 32) | (self.config.seed & 0xFFFFFFFF)  # "SITL" + seed
        return mavlink.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid)
