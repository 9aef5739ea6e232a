"""Delay compensation: a bounded history of filter states, one node per IMU sample.

Every measurement carries its time of validity ``t``. It is attached to the newest node
at or before ``t`` (the measurement model bridges the remaining < 1 IMU period), and if
that node is not the newest — the measurement is late, or arrived out of validity order
with another sensor's — the filter restarts from that node's stored prior, fuses all of
the node's measurements in validity order, and re-propagates to now one stored IMU sample
at a time, re-fusing every later measurement already in the history. The replay calls the
very same predict/correct functions as live filtering, so the result equals, to rounding,
a filter that received everything in validity order; ``delay = 0`` is the plain EKF
(every measurement lands on the newest node and is fused directly).

The history holds ``capacity`` nodes (sized by the caller from the largest sensor
latency); a measurement older than the oldest node is dropped and counted.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .ekf import ErrorStateEKF, Imu, InnovationGate, Innovation, Nominal, State

Builder = Callable[[Nominal, float], "Innovation | None"]
"""Measurement model: ``(nominal state at the node, t_valid - t_node) -> Innovation``."""


@dataclass(slots=True)
class Record:
    """A measurement in the history and its latest fusion outcome."""

    t: float
    seq: int
    kind: str
    build: Builder
    forced: bool = False  # fused with recovery when first seen; replays repeat that
    accepted: bool | None = None  # None: the model found it unusable


class Node:
    """The filter at one IMU sample: prior (after prediction) and posterior (after this
    node's measurements); ``imu`` is the sample taken at ``t``."""

    __slots__ = ("t", "imu", "x_prior", "P_prior", "x", "P", "records")

    def __init__(self, t: float, imu: Imu, x: State, P: np.ndarray):
        self.t, self.imu = t, imu
        self.x_prior = self.x = x
        self.P_prior = self.P = P
        self.records: list[Record] = []


class DelayCompensatedFilter:
    """The EKF with its history: feed IMU samples and measurements in arrival order."""

    def __init__(self, core: ErrorStateEKF, capacity: int, gates: dict[str, InnovationGate]):
        if capacity < 2:
            raise ValueError("history capacity must be at least 2 nodes")
        self.core = core
        self.capacity = capacity
        self.gates = gates
        self.nodes: list[Node] = []
        self._times: list[float] = []
        self._seq = 0
        self.replayed_steps = 0

    @property
    def started(self) -> bool:
        return bool(self.nodes)

    @property
    def newest(self) -> Node:
        return self.nodes[-1]

    def start(self, t: float, imu: Imu, x: State, P: np.ndarray) -> None:
        """(Re)initialise the history with a single node."""
        self.nodes = [Node(t, imu, x, P)]
        self._times = [t]

    def add_imu(self, t: float, imu: Imu) -> bool:
        """Propagate to a new IMU sample; False (and nothing done) if ``t`` is not newer."""
        last = self.nodes[-1]
        dt = t - last.t
        if not dt > 0.0:
            return False
        x, P = self.core.predict(last.x, last.P, last.imu, imu, dt)
        self.nodes.append(Node(t, imu, x, P))
        self._times.append(t)
        if len(self.nodes) > self.capacity:
            del self.nodes[0]
            del self._times[0]
        return True

    def fuse(self, kind: str, t: float, build: Builder) -> str:
        """Fuse a measurement valid at ``t``; returns ``"accepted"``, ``"rejected"``,
        ``"recovered"``, ``"invalid"`` (the model refused it) or ``"dropped"`` (older
        than the history)."""
        gate = self.gates[kind]
        if not self.nodes or t < self._times[0]:
            gate.dropped += 1
            return "dropped"
        k = bisect.bisect_right(self._times, t) - 1
        node = self.nodes[k]
        self._seq += 1
        rec = Record(t, self._seq, kind, build)
        bisect.insort(node.records, rec, key=lambda r: (r.t, r.seq))
        if k == len(self.nodes) - 1 and node.records[-1] is rec:
            node.x, node.P = self._fuse_record(rec, node, node.x, node.P, first=True)
        else:
            self._replay_from(k, rec)
        if rec.accepted is None:
            return "invalid"
        return ("recovered" if rec.forced else "accepted") if rec.accepted else "rejected"

    def _replay_from(self, k: int, new: Record) -> None:
        nodes, core = self.nodes, self.core
        node = nodes[k]
        x, P = node.x_prior, node.P_prior
        for rec in node.records:
            x, P = self._fuse_record(rec, node, x, P, first=rec is new)
        node.x, node.P = x, P
        for j in range(k + 1, len(nodes)):
            prev, node = node, nodes[j]
            x, P = core.predict(x, P, prev.imu, node.imu, node.t - prev.t)
            node.x_prior, node.P_prior = x, P
            for rec in node.records:
                x, P = self._fuse_record(rec, node, x, P, first=False)
            node.x, node.P = x, P
        self.replayed_steps += len(nodes) - 1 - k

    def _fuse_record(self, rec: Record, node: Node, x: State, P: np.ndarray,
                     first: bool) -> tuple[State, np.ndarray]:
        """Fuse one record into ``(x, P)`` at ``node``. On first sight the gate decides
        (and may call for recovery) and counts; a replay repeats the recorded decision
        to recover and only moves the accepted/rejected counts if the outcome flipped."""
        gate = self.gates[rec.kind]
        inn = rec.build(Nominal(x, node.imu), rec.t - node.t)
        if inn is None:
            if first:
                gate.invalid += 1
            rec.accepted = None
            return x, P
        dof = len(inn.residual)
        x1, P1, ok, nis = self.core.correct(x, P, inn, gate.threshold(dof), recover=rec.forced)
        if first:
            if not ok and gate.on_reject(rec.t):
                rec.forced = True
                x1, P1, ok, nis = self.core.correct(x, P, inn, recover=True)
            elif ok:
                gate.on_accept()
            gate.record_nis(nis, dof)
        elif rec.accepted is not None and ok != rec.accepted and not rec.forced:
            step = 1 if ok else -1
            gate.accepted += step
            gate.rejected -= step
        rec.accepted = ok
        return (x1, P1) if ok else (x, P)

    def state_at(self, t: float) -> tuple[State, np.ndarray, Imu] | None:
        """``(x, P, imu)`` at time ``t`` inside the history (or ahead of its newest node,
        extrapolated on the last IMU sample); None before the oldest node. Between nodes
        the step is taken with the IMU linearly interpolated to ``t``."""
        k = bisect.bisect_right(self._times, t) - 1
        if k < 0:
            return None
        node = self.nodes[k]
        dt = t - node.t
        if dt == 0.0:
            return node.x, node.P, node.imu
        if k + 1 < len(self.nodes):
            nxt = self.nodes[k + 1]
            f = dt / (nxt.t - node.t)
            imu = tuple(a + f * (b - a) for a, b in zip(node.imu, nxt.imu))
        else:
            imu = node.imu
        x, P = self.core.predict(node.x, node.P, node.imu, imu, dt)
        return x, P, imu
