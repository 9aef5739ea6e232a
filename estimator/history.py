"""Delay compensation: a time-bounded history of filter nodes, replayed lazily.

IMU samples are integrated into filter nodes (:func:`~estimator.ekf.integrate`): one
node per sample, or — with a filter period — one at the first sample at or after every
multiple of the period (EKF2's IMU down-sampling), plus one at the sample at or before
every measurement's time of validity, so that no measurement is ever bridged over more
than one IMU sample. Each node keeps the raw samples of its interval, so a node can be
split there when a late measurement falls inside it. The periodic nodes depend on the
sample times alone, so a filter fed late data ends up with exactly the nodes of one fed
in validity order; on the clock's multiples of the period, they coincide with the nodes
of sensors sampled at divisors of the filter rate.

A measurement is fused at its node from the node's prior, in validity order with the
node's other measurements, and everything after the node is marked stale; the stale
nodes are re-propagated — with the very same predict/correct functions as live filtering,
re-fusing every later measurement — only when something newer is needed: the next
``state_at``, a measurement at a later node, or the node about to leave the history. A GNSS
fix's position and velocity, or any other measurements arriving between two state
queries, therefore cost one replay. The result equals, to rounding, a filter that received
everything in validity order; ``delay = 0`` is the plain EKF (every measurement lands on
the newest node and nothing is replayed).

The history spans ``horizon`` seconds (the largest sensor latency plus a margin) whatever
rate the IMU is delivered at, with at most ``capacity`` nodes as a bound against floods; a
measurement older than the oldest node is dropped and counted.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .ekf import DELTA_ZERO, Delta, ErrorStateEKF, Imu, InnovationGate, Innovation, Nominal, State, integrate

Builder = Callable[[Nominal, float], "Innovation | None"]
"""Measurement model: ``(nominal state at the node, t_valid - t_node) -> Innovation``."""

Samples = list  # of (t, Imu), in time order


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
    node's measurements). ``imu`` is the sample taken at ``t``; ``samples`` the raw samples
    of the interval since the previous node (ending with ``(t, imu)``) and ``delta`` their
    integral (None for the first node)."""

    __slots__ = ("t", "imu", "samples", "delta", "x_prior", "P_prior", "x", "P", "records")

    def __init__(self, t: float, imu: Imu, samples: Samples, delta: Delta | None):
        self.t, self.imu, self.samples, self.delta = t, imu, samples, delta
        self.x_prior = self.x = None
        self.P_prior = self.P = None
        self.records: list[Record] = []


def fold(u0: Imu, t0: float, samples: Samples) -> Delta:
    """Increments of ``samples`` after the sample ``u0`` taken at ``t0``."""
    d = DELTA_ZERO
    for t, u in samples:
        d = integrate(d, u0, u, t - t0)
        u0, t0 = u, t
    return d


class DelayCompensatedFilter:
    """The EKF with its history: feed IMU samples and measurements in arrival order.

    ``period`` (s): filter node period for IMU down-sampling, 0 for a node per sample.
    """

    def __init__(self, core: ErrorStateEKF, horizon: float, capacity: int, gates: dict[str, InnovationGate],
                 period: float = 0.0):
        if capacity < 2:
            raise ValueError("history capacity must be at least 2 nodes")
        if not horizon > 0.0 or not period >= 0.0:
            raise ValueError("history horizon must be positive and the filter period not negative")
        self.core = core
        self.horizon = horizon
        self.capacity = capacity
        self.period = period
        self.gates = gates
        self.nodes: list[Node] = []
        self._times: list[float] = []
        self._pending: Samples = []  # samples after the newest node
        self._pending_delta: Delta = DELTA_ZERO
        self._last = (0.0, ())  # the newest sample (t, imu)
        self._fresh = 0  # nodes[:_fresh] hold current priors and posteriors
        self._latest: tuple | None = None  # cached state at the newest sample
        self._seq = 0
        self.replayed_steps = 0

    @property
    def started(self) -> bool:
        return bool(self.nodes)

    @property
    def newest_t(self) -> float:
        """Time of the newest IMU sample (which may lie after the newest node)."""
        return self._last[0]

    @property
    def newest(self) -> Node:
        """The newest node, brought up to date."""
        self._refresh(len(self.nodes) - 1)
        return self.nodes[-1]

    def start(self, t: float, imu: Imu, x: State, P: np.ndarray) -> None:
        """(Re)initialise the history with a single node."""
        node = Node(t, imu, [], None)
        node.x_prior = node.x = x
        node.P_prior = node.P = P
        self.nodes, self._times = [node], [t]
        self._pending, self._pending_delta = [], DELTA_ZERO
        self._last = (t, imu)
        self._fresh = 1
        self._latest = None

    # --- inputs ---------------------------------------------------------------------------

    def add_imu(self, t: float, imu: Imu) -> bool:
        """Integrate a new IMU sample; False (and nothing done) if ``t`` is not newer."""
        t_prev, u_prev = self._last
        dt = t - t_prev
        if not dt > 0.0:
            return False
        self._pending.append((t, imu))
        self._pending_delta = integrate(self._pending_delta, u_prev, imu, dt)
        self._last = (t, imu)
        self._latest = None
        p = self.period
        # 1 ns of slack: a sample stamped on a multiple of the period closes it despite rounding.
        if p == 0.0 or math.floor(t / p + 1e-9 / p) > math.floor(t_prev / p + 1e-9 / p):
            self._close(len(self._pending))
        return True

    def fuse(self, kind: str, t: float, build: Builder) -> str:
        """Fuse a measurement valid at ``t``; returns ``"accepted"``, ``"rejected"``,
        ``"recovered"``, ``"invalid"`` (the model refused it, or ``t`` is not finite) or
        ``"dropped"`` (older than the history)."""
        gate = self.gates[kind]
        if not math.isfinite(t):
            gate.invalid += 1
            return "invalid"
        if not self.nodes or t < self._times[0]:
            gate.dropped += 1
            return "dropped"
        k = self._node_for(t)
        self._refresh(k)
        node = self.nodes[k]
        self._seq += 1
        rec = Record(t, self._seq, kind, build)
        bisect.insort(node.records, rec, key=lambda r: (r.t, r.seq))
        if node.records[-1] is rec:
            node.x, node.P = self._fuse_record(rec, node, node.x, node.P, first=True)
        else:  # before a measurement already fused here: the node's fusions in validity order
            x, P = node.x_prior, node.P_prior
            for r in node.records:
                x, P = self._fuse_record(r, node, x, P, first=r is rec)
            node.x, node.P = x, P
        if rec.accepted:  # a rejected or unusable measurement leaves every later node as it was
            self._fresh = k + 1
            self._latest = None
        if rec.accepted is None:
            return "invalid"
        return ("recovered" if rec.forced else "accepted") if rec.accepted else "rejected"

    # --- outputs --------------------------------------------------------------------------

    def latest(self) -> tuple[float, State, np.ndarray, Imu]:
        """``(t, x, P, imu)`` at the newest IMU sample."""
        if self._latest is None:
            node = self.newest
            t, imu = self._last
            if self._pending:
                x, P = self.core.predict(node.x, node.P, self._pending_delta)
            else:
                x, P = node.x, node.P
            self._latest = (t, x, P, imu)
        return self._latest

    def state_at(self, t: float) -> tuple[State, np.ndarray, Imu] | None:
        """``(x, P, imu)`` at time ``t`` inside the history (or ahead of its newest sample,
        extrapolated on the last IMU sample); None before the oldest node. Between samples
        the step is taken with the IMU linearly interpolated to ``t``."""
        k = bisect.bisect_right(self._times, t) - 1
        if k < 0:
            return None
        self._refresh(k)
        node = self.nodes[k]
        if t == node.t:
            return node.x, node.P, node.imu
        following = self.nodes[k + 1].samples if k + 1 < len(self.nodes) else self._pending
        m = bisect.bisect_right(following, t, key=lambda s: s[0])
        if following is self._pending and m == len(following):
            if t == self._last[0]:
                return self.latest()[1:]
            d, (t0, u0) = self._pending_delta, self._last
        else:
            d = fold(node.imu, node.t, following[:m])
            t0, u0 = following[m - 1] if m else (node.t, node.imu)
        imu = u0
        if m < len(following):  # interpolate towards the next sample
            t1, u1 = following[m]
            f = (t - t0) / (t1 - t0)
            imu = tuple(a + f * (b - a) for a, b in zip(u0, u1))
        if t > t0:
            d = integrate(d, u0, imu, t - t0)
        x, P = self.core.predict(node.x, node.P, d)
        return x, P, imu

    # --- mechanics ------------------------------------------------------------------------

    def _node_for(self, t: float) -> int:
        """Index of the node at the newest sample at or before ``t``, made if need be by
        closing the pending samples or splitting a node's interval there."""
        k = bisect.bisect_right(self._times, t) - 1
        if k + 1 == len(self.nodes):
            m = bisect.bisect_right(self._pending, t, key=lambda s: s[0])
            if m:
                self._close(m)  # may trim the oldest node: index from the end
                return len(self.nodes) - 1
            return k
        later = self.nodes[k + 1]
        m = bisect.bisect_right(later.samples, t, key=lambda s: s[0])
        if m == 0:
            return k
        node = self.nodes[k]
        head, tail = later.samples[:m], later.samples[m:]
        t_split, u_split = head[-1]
        split = Node(t_split, u_split, head, fold(node.imu, node.t, head))
        later.samples, later.delta = tail, fold(u_split, t_split, tail)
        self.nodes.insert(k + 1, split)
        self._times.insert(k + 1, t_split)
        self._fresh = min(self._fresh, k + 1)
        self._latest = None  # the later nodes are stepped differently now
        return k + 1

    def _close(self, m: int) -> None:
        """Make a node of the first ``m`` pending samples."""
        pending = self._pending
        head = pending[:m]
        t, imu = head[-1]
        delta = self._pending_delta if m == len(pending) else fold(self.nodes[-1].imu, self.nodes[-1].t, head)
        node = Node(t, imu, head, delta)
        if self._fresh == len(self.nodes):
            prev = self.nodes[-1]
            node.x_prior, node.P_prior = node.x, node.P = self.core.predict(prev.x, prev.P, delta)
            self._fresh += 1
        self.nodes.append(node)
        self._times.append(t)
        self._latest = None
        self._pending = pending[m:]
        self._pending_delta = fold(imu, t, self._pending) if self._pending else DELTA_ZERO
        self._trim()

    def _trim(self) -> None:
        """Drop the nodes no measurement can land on any more: older than the one at or
        before ``horizon`` s before the newest, or beyond ``capacity``."""
        nodes, times = self.nodes, self._times
        limit = times[-1] - self.horizon
        while len(nodes) > self.capacity or (len(nodes) > 2 and times[1] <= limit):
            if self._fresh < 2:
                self._refresh(1)  # node 1's prior needs node 0
            del nodes[0], times[0]
            self._fresh -= 1
            nodes[0].samples = []  # the interval before the oldest node is never split

    def _refresh(self, k: int) -> None:
        """Re-propagate the stale nodes up to index ``k``, re-fusing their measurements."""
        nodes, core = self.nodes, self.core
        j = self._fresh
        if j > k:
            return
        prev = nodes[j - 1]
        x, P = prev.x, prev.P
        for i in range(j, k + 1):
            node = nodes[i]
            x, P = core.predict(x, P, node.delta)
            node.x_prior, node.P_prior = x, P
            for rec in node.records:
                x, P = self._fuse_record(rec, node, x, P, first=False)
            node.x, node.P = x, P
        self.replayed_steps += k + 1 - j
        self._fresh = k + 1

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
