"""The trajectory abstraction: flat outputs in, full reference state out.

A concrete trajectory only provides its flat outputs (position and its derivatives up to
snap, yaw and its first two derivatives); attitude, body rates, angular acceleration and
collective thrust follow by differential flatness (``offboard.flatness``).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from .model import GRAVITY


@dataclass(frozen=True)
class FlatOutputs:
    """Flat outputs at times ``t`` (N,): p, v, a, j, s (N, 3) in world ENU; yaw and its
    first two derivatives (N,)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    s: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray
    yaw_acc: np.ndarray


@dataclass(frozen=True)
class Reference:
    """Full reference state at times ``t`` (N,).

    p, v, a, j, s: (N, 3) world ENU. q: (N, 4) body -> world. omega, omega_dot: (N, 3) body
    FLU rates (rad/s) and angular accelerations (rad/s²). thrust: (N,) mass-normalised
    collective thrust (m/s², along body +z). yaw: (N,) rad.
    """

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    s: np.ndarray
    yaw: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    omega_dot: np.ndarray
    thrust: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def row(self, i: int) -> "Reference":
        """The i-th sample as a length-1 reference."""
        sl = slice(i, i + 1) if i != -1 else slice(-1, None)
        return Reference(**{k: getattr(self, k)[sl] for k in self.__dataclass_fields__})


class Trajectory(ABC):
    """A time-parametrised reference, defined on ``[0, duration]``; held constant outside."""

    name: str = "trajectory"
    gravity: float = GRAVITY

    @property
    @abstractmethod
    def duration(self) -> float:
        """Length in seconds."""

    @abstractmethod
    def flat(self, t: np.ndarray) -> FlatOutputs:
        """Flat outputs at times ``t`` (N,), already clipped to ``[0, duration]``."""

    def sample(self, t: np.ndarray | float) -> Reference:
        """Full reference state at times ``t`` (scalar or (N,)); always returns (N,)-shaped fields."""
        from .flatness import reference_from_flat

        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        ref = reference_from_flat(self.flat(tt), gravity=self.gravity)
        # Report the requested times, not the clipped ones, so callers can index by them.
        return Reference(**{**{k: getattr(ref, k) for k in ref.__dataclass_fields__}, "t": np.atleast_1d(np.asarray(t, dtype=float))})

    def times(self, dt: float) -> np.ndarray:
        """Uniform sample times covering the whole trajectory, including its end."""
        n = int(np.floor(self.duration / dt + 1e-9)) + 1
        return np.arange(n) * dt


class PositionTable:
    """A trajectory's position (3,) at any time by linear interpolation in a table built
    once (``resolution`` s; at 10 ms the chord error is a h²/8 ≈ 0.5 mm at 38 m/s²). For
    monitors that need the reference every tick: sampling a trajectory through its
    flatness map costs milliseconds per call."""

    def __init__(self, trajectory: Trajectory, resolution: float = 0.01):
        n = int(np.ceil(trajectory.duration / resolution)) + 1
        self.t = np.linspace(0.0, trajectory.duration, n)
        self.p = trajectory.flat(self.t).p

    def __call__(self, t: float) -> np.ndarray:
        """Position at ``t`` (held at the ends), world ENU."""
        return np.array([np.interp(t, self.t, self.p[:, j]) for j in range(3)])
