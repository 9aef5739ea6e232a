"""Trajectories flown one after another as one: climb to the start, settle, fly the lap.

One trajectory object for the whole flight lets the controller build its reference table
once, at take-off, and preview each part's beginning from the end of the one before,
instead of rebuilding the table (tens of milliseconds for a lap) at the moment the lap
starts.
"""
from __future__ import annotations

import numpy as np

from .library import HoverTrajectory
from .trajectory import FlatOutputs, Trajectory


class ChainedTrajectory(Trajectory):
    """``parts`` back to back; each must end where and how (at rest) the next begins."""

    def __init__(self, parts: list[Trajectory], name: str | None = None):
        if not parts:
            raise ValueError("a chain needs at least one trajectory")
        self.parts = list(parts)
        self.starts = np.concatenate([[0.0], np.cumsum([p.duration for p in parts])])
        self.name = name or "+".join(p.name for p in parts)
        self.gravity = parts[0].gravity

    @property
    def duration(self) -> float:
        return float(self.starts[-1])

    def start_of(self, index: int) -> float:
        """Chain time at which part ``index`` begins."""
        return float(self.starts[index])

    def flat(self, t: np.ndarray) -> FlatOutputs:
        t = np.asarray(t, dtype=float)
        which = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.parts) - 1)
        fields = {k: np.zeros((len(t), 3)) for k in ("p", "v", "a", "j", "s")}
        fields.update({k: np.zeros(len(t)) for k in ("yaw", "yaw_rate", "yaw_acc")})
        for i in np.unique(which):
            sel = which == i
            part = self.parts[i]
            local = np.clip(t[sel] - self.starts[i], 0.0, part.duration)
            f = part.flat(local)
            for k in fields:
                fields[k][sel] = getattr(f, k)
        return FlatOutputs(t=t, **fields)


def climb_settle_fly(takeoff: Trajectory, settle_s: float, trajectory: Trajectory) -> ChainedTrajectory:
    """``takeoff``, a hover of ``settle_s`` at its end, then ``trajectory``."""
    end = takeoff.sample(takeoff.duration)
    hover = HoverTrajectory(end.p[0], settle_s, float(end.yaw[0]))
    return ChainedTrajectory([takeoff, hover, trajectory], name=trajectory.name)
