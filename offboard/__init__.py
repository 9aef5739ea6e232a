"""Trajectories, reference sampling, the quadrotor model and controllers."""
from .model import GRAVITY, VehicleParams, allocation_matrix, rotor_positions
from .trajectory import FlatOutputs, PositionTable, Reference, Trajectory

__all__ = ["GRAVITY", "VehicleParams", "allocation_matrix", "rotor_positions", "FlatOutputs", "PositionTable", "Reference", "Trajectory"]
from .disturbance import DisturbanceConfig, DisturbanceEstimator
from .mpc import MpcConfig, MpcController, Prediction
from .mpc_bench import mpc_benchmark
from .sampler import ReferenceSampler

__all__ += ["DisturbanceConfig", "DisturbanceEstimator", "MpcConfig", "MpcController", "Prediction", "mpc_benchmark", "ReferenceSampler"]
from .control import Controller, RateCommand, WindowController
from .geometric import GeometricConfig, GeometricController
from .rate_model import RateFit, identify_rates
from .thrust_model import ThrustModel

__all__ += ["Controller", "RateCommand", "WindowController", "GeometricConfig", "GeometricController", "RateFit", "identify_rates", "ThrustModel"]
from .chain import ChainedTrajectory, climb_settle_fly
from .csvtraj import SampledTrajectory, export_csv, load_csv
from .flatness import reference_from_flat, twist_yaw
from .library import TRAJECTORY_NAMES, CircleTrajectory, HoverTrajectory, LibraryConfig, make_trajectory
from .polynomial import PolynomialTrajectory, TimeAllocation, min_snap_coefficients, plan_min_snap
from .stats import trajectory_statistics

__all__ += ["ChainedTrajectory", "climb_settle_fly", "SampledTrajectory", "export_csv", "load_csv", "reference_from_flat", "twist_yaw", "TRAJECTORY_NAMES", "CircleTrajectory", "HoverTrajectory", "LibraryConfig", "make_trajectory", "PolynomialTrajectory", "TimeAllocation", "min_snap_coefficients", "plan_min_snap", "trajectory_statistics"]
from . import library
from .pilot import Pilot, PilotCommand, PilotConfig

__all__ += ["library", "Pilot", "PilotCommand", "PilotConfig"]
