"""An unmodified MAVSDK client (the native ``mavsdk`` 4.x binding) flies the virtual vehicle:
connects on the offboard-API link, sees telemetry, arms, climbs in offboard on attitude-rate
+ thrust setpoints, lands with ``action.land`` and sees it disarm on the ground."""
from __future__ import annotations

import math
import socket
import time

import pytest

try:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import AttitudeRate, Offboard
    from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry
except (ImportError, OSError) as e:  # the package or its native library
    pytest.skip(f"mavsdk cannot be imported: {e}", allow_module_level=True)

from sitl import SimConfig, hover_throttle
from sitl.virtual import VirtualVehicle, VirtualVehicleConfig
from sitl.virtual_mavlink import MavlinkPortConfig


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, f"timed out after {timeout} s waiting for {what}"
        time.sleep(0.05)


def test_mavsdk_arms_flies_offboard_and_lands():
    sim = SimConfig()
    port = _free_udp_port()
    config = VirtualVehicleConfig(
        companion=MavlinkPortConfig(local_port=0, remote_port=port),
        gcs=MavlinkPortConfig(local_port=0, remote_port=_free_udp_port(), profile="normal"),
        arm_ready_s=0.5,
    )
    vehicle = VirtualVehicle(sim, config)
    vehicle.start()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        origin = sim.gnss
        _until(lambda: math.isfinite(telemetry.position().latitude_deg), 5.0, "a position")
        position = telemetry.position()
        assert position.latitude_deg == pytest.approx(origin.origin_lat_deg, abs=1e-6)
        assert position.longitude_deg == pytest.approx(origin.origin_lon_deg, abs=1e-6)
        _until(lambda: math.isfinite(telemetry.attitude_quaternion().w), 5.0, "an attitude")
        assert telemetry.flight_mode() == FlightMode.HOLD
        assert not telemetry.armed()
        _until(lambda: telemetry.landed_state() == LandedState.ON_GROUND, 3.0, "landed state on the ground")
        _until(lambda: telemetry.health().is_armable, 5.0, "armable")

        action.arm()
        _until(telemetry.armed, 3.0, "armed")
        # What MAVSDK's offboard example does: one setpoint, then start. PX4 accepts that
        # (one setpoint within COM_OF_LOSS_T); so must the virtual vehicle.
        offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, hover_throttle(sim) + 0.1))
        offboard.start()
        _until(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 3.0, "offboard mode")
        _until(lambda: telemetry.position().relative_altitude_m > 1.0, 8.0, "a climb above 1 m")
        _until(telemetry.in_air, 2.0, "in air")

        action.land()
        _until(lambda: telemetry.flight_mode() == FlightMode.LAND, 3.0, "land mode")
        _until(lambda: not telemetry.armed(), 15.0, "disarm after landing")
        # HEARTBEAT and EXTENDED_SYS_STATE are separate messages: the landed state may come
        # a few ms after the disarm.
        _until(lambda: telemetry.landed_state() == LandedState.ON_GROUND, 1.0, "landed state on the ground")
        assert telemetry.position().relative_altitude_m == pytest.approx(0.0, abs=0.05)
    finally:
        sdk.destroy()
        summary = vehicle.stop()
    assert not vehicle.sim.crashed
    assert vehicle.truth_log()["p"][:, 2].max() > 1.0
    assert summary["counters"]["setpoints"] > 20
    assert not summary["counters"]["handler_errors"], summary["counters"].get("last_handler_error")
    kinds = [e["event"] for e in summary["events"]]
    assert kinds.index("arm") < kinds.index("disarm")
