"""State estimation: pure math (quaternions, geodesy, measurement types, the EKF)."""
from . import geodesy, quaternion
from .geodesy import LocalFrame
from .measurements import AttitudeSample, FixQuality, GnssFix, ImuSample, MagSample, NavState

__all__ = [
    "geodesy", "quaternion", "LocalFrame",
    "AttitudeSample", "FixQuality", "GnssFix", "ImuSample", "MagSample", "NavState",
]
