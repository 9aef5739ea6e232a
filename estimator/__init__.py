"""State estimation: pure math (quaternions, geodesy, measurement types, the EKF)."""
from . import geodesy, quaternion
from .geodesy import LocalFrame
from .measurements import (AttitudeSample, ErrorBlock, FixQuality, GnssFix, ImuSample, MagSample, NavState,
                           error_covariance)

__all__ = [
    "geodesy", "quaternion", "LocalFrame",
    "AttitudeSample", "ErrorBlock", "FixQuality", "GnssFix", "ImuSample", "MagSample", "NavState",
    "error_covariance",
]

from . import fusion, presets, synthetic
from .adaptation import AdaptationConfig
from .alignment import AlignmentConfig
from .ekf import GRAVITY, ErrorStateEKF, Innovation, InnovationGate, NoiseParams
from .facade import Estimator, EstimatorConfig
from .history import DelayCompensatedFilter
from .initialization import MotionAlignmentConfig
from .magcal import MagCalibration, fit_ellipsoid
from .presets import PRESETS
from .synthetic import benchmark

__all__ += [
    "GRAVITY", "fusion", "presets", "synthetic", "AdaptationConfig", "AlignmentConfig", "MotionAlignmentConfig", "ErrorStateEKF", "Innovation", "InnovationGate",
    "NoiseParams", "Estimator", "EstimatorConfig", "DelayCompensatedFilter", "MagCalibration",
    "fit_ellipsoid", "PRESETS", "benchmark",
]
