"""Trajectories, reference sampling, the quadrotor model and controllers."""
from .model import GRAVITY, VehicleParams, allocation_matrix, rotor_positions
from .trajectory import FlatOutputs, Reference, Trajectory

__all__ = ["GRAVITY", "VehicleParams", "allocation_matrix", "rotor_positions", "FlatOutputs", "Reference", "Trajectory"]
from .disturbance import DisturbanceConfig, DisturbanceEstimator
from .mpc import MpcConfig, MpcController, mpc_benchmark
from .sampler import ReferenceSampler

__all__ += ["DisturbanceConfig", "DisturbanceEstimator", "MpcConfig", "MpcController", "mpc_benchmark", "ReferenceSampler"]
from .control import Controller, RateCommand
from .geometric import GeometricConfig, GeometricController
from .thrust_model import ThrustModel

__all__ += ["Controller", "RateCommand", "GeometricConfig", "GeometricController", "ThrustModel"]
