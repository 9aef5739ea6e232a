"""State estimation: pure math (quaternions, geodesy, measurement types, the EKF)."""
from . import geodesy, quaternion
from .geodesy import LocalFrame
from .measurements import AttitudeSample, FixQuality, GnssFix, ImuSample, MagSample, NavState

__all__ = [
    "geodesy", "quaternion", "LocalFrame",
    "AttitudeSample", "FixQuality", "GnssFix", "ImuSample", "MagSample", "NavState",
]

from . import fusion, presets, synthetic
from .alignment import AlignmentConfig
from .ekf import GRAVITY, ErrorStateEKF, Innovation, InnovationGate, NoiseParams
from .facade import Estimator, EstimatorConfig
from .history import DelayCompensatedFilter
from .magcal import MagCalibration, fit_ellipsoid
from .presets import PRESETS
from .synthetic import benchmark

__all__ += [
    "GRAVITY", "fusion", "presets", "synthetic", "AlignmentConfig", "ErrorStateEKF", "Innovation", "InnovationGate",
    "NoiseParams", "Estimator", "EstimatorConfig", "DelayCompensatedFilter", "MagCalibration",
    "fit_ellipsoid", "PRESETS", "benchmark",
]
