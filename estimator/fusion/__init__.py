"""Measurement units: each turns one measurement and the nominal state at its time of
validity into an :class:`~estimator.ekf.Innovation` (residual, Jacobian, noise), or None
when the measurement is unusable. They hold no state and never touch the covariance."""
from . import attitude, gnss, mag, velocity

__all__ = ["attitude", "gnss", "mag", "velocity"]
