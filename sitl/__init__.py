"""The simulated world: rigid-body quadrotor, PX4-like flight controller, sensor models, virtual vehicle."""
from ._kernel_cache import drop_stale_kernels

drop_stale_kernels()

from .fc import FcConfig, FcMode, FlightController
from .faults import FAULT_KINDS, Fault, FaultConfig, FaultInjector, fault_metrics, parse_fault
from .sensors import (
    AttitudeConfig, AttitudeSensor, GnssConfig, GnssSensor, ImuConfig, ImuSensor, MagConfig, MagSensor,
)
from .scenarios import calibration_dance, heading_errors, rate_identification_flight, thrust_identification_flight
from .vehicle import SimConfig, SimVehicle, TruthState, hover_throttle, lockstep_speed
from .world import GroundConfig, World
from .virtual import DeviceFault, VirtualVehicle, VirtualVehicleConfig, add_vehicle_arguments, config_from_args, run_vehicle
from .virtual_mavlink import MavlinkPortConfig, Px4AutoMode, Px4MainMode
from .px4_bridge import Px4Bridge, Px4BridgeConfig
from .px4_sitl import Px4NotFound, Px4Ports, Px4Sitl, px4_files

__all__ = [
    "FcConfig", "FcMode", "FlightController",
    "FAULT_KINDS", "Fault", "FaultConfig", "FaultInjector", "fault_metrics", "parse_fault",
    "AttitudeConfig", "AttitudeSensor", "GnssConfig", "GnssSensor", "ImuConfig", "ImuSensor",
    "MagConfig", "MagSensor",
    "calibration_dance", "heading_errors", "rate_identification_flight", "thrust_identification_flight",
    "SimConfig", "SimVehicle", "TruthState", "hover_throttle", "lockstep_speed",
    "GroundConfig", "World",
    "DeviceFault", "VirtualVehicle", "VirtualVehicleConfig", "add_vehicle_arguments", "config_from_args",
    "run_vehicle", "MavlinkPortConfig", "Px4AutoMode", "Px4MainMode",
    "Px4Bridge", "Px4BridgeConfig", "Px4NotFound", "Px4Ports", "Px4Sitl", "px4_files",
]
