"""The simulated world: rigid-body quadrotor, PX4-like flight controller, sensor models, virtual vehicle."""
from .fc import FcConfig, FcMode, FlightController
from .sensors import (
    AttitudeConfig, AttitudeSensor, GnssConfig, GnssSensor, ImuConfig, ImuSensor, MagConfig, MagSensor,
)
from .scenarios import calibration_dance, heading_errors, thrust_identification_flight
from .vehicle import SimConfig, SimVehicle, TruthState, hover_throttle, lockstep_speed
from .world import GroundConfig, World

__all__ = [
    "FcConfig", "FcMode", "FlightController",
    "AttitudeConfig", "AttitudeSensor", "GnssConfig", "GnssSensor", "ImuConfig", "ImuSensor",
    "MagConfig", "MagSensor",
    "calibration_dance", "heading_errors", "thrust_identification_flight",
    "SimConfig", "SimVehicle", "TruthState", "hover_throttle", "lockstep_speed",
    "GroundConfig", "World",
]
