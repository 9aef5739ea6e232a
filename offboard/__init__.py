"""Trajectories, reference sampling, the quadrotor model and controllers."""
from .model import GRAVITY, VehicleParams, allocation_matrix, rotor_positions
from .trajectory import FlatOutputs, Reference, Trajectory

__all__ = ["GRAVITY", "VehicleParams", "allocation_matrix", "rotor_positions", "FlatOutputs", "Reference", "Trajectory"]
