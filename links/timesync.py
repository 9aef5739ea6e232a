"""MAVLink TIMESYNC (v2, nanoseconds) with the FC, and the FC clock map that uses it.

The exchange: we send ``TIMESYNC(tc1=0, ts1=our clock, ns)``; the FC answers
``TIMESYNC(tc1=its clock, ns, ts1=ours echoed)``. On the answer's arrival ``t``:
RTT = ``t − ts1``, and the FC clock read ``tc1`` about half-way, so one sample of
``offset = fc − local`` is ``tc1 − (ts1 + t)/2``, wrong by at most RTT/2 (the asymmetry of
the two legs). The FC asks us the same (``tc1 = 0`` from it) and the link answers at once.

The filter (:class:`TimeSync`): samples with an RTT above ``max_rtt_s`` are dropped (as
PX4 does, 10 ms). Of the last ``window`` accepted samples, the lower half by RTT (the least
queued, so the least asymmetric) is fitted with a line, offset = a + b·t: the slope is the
clock rate difference (a crystal's 10-100 ppm; PX4 SITL's lockstep clock runs 0.5-0.9 %
slow). It is ``converged`` after ``converge_samples`` accepted samples (PX4's own filter, a
double exponential smoother, needs 500). Once converged, a sample far from the fit
(``max_deviation_s``) is not used; ``max_deviations`` of them in a row (an FC reboot, a
clock step) reset the filter. Everything is a function of the (arrival, tc1, ts1)
sequence, so replay of a recording reproduces it.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .clockmap import ClockMap, ClockMapConfig

_NS = 1e-9
_LEAD_PERCENTILE = 98.0


@dataclass(frozen=True)
class TimesyncConfig:
    """``rate_hz``: our TIMESYNC requests per second (0: none sent; the FC's requests are
    still answered). ``max_rtt_s``: slower exchanges are not used. ``window``: accepted
    samples the fit is over. ``converge_samples``: accepted samples (since the last reset)
    before the offset is used. ``max_deviation_s`` / ``max_deviations``: once converged, a
    sample this far from the fit is not used, and this many in a row reset the filter."""

    rate_hz: float = field(default=10.0, metadata={"range": (0.0, 100.0), "unit": "Hz"})
    max_rtt_s: float = field(default=0.01, metadata={"range": (1e-4, 1.0), "unit": "s"})
    window: int = field(default=64, metadata={"range": (4, 4096)})
    converge_samples: int = field(default=20, metadata={"range": (2, 4096)})
    max_deviation_s: float = field(default=0.1, metadata={"range": (1e-4, 10.0), "unit": "s"})
    max_deviations: int = field(default=5, metadata={"range": (1, 100)})

    def __post_init__(self) -> None:
        if self.converge_samples > self.window:
            raise ValueError(f"converge_samples {self.converge_samples} is larger than window {self.window}")


class TimeSync:
    """TIMESYNC offset estimator (module docstring). ``counters``: ``responses`` (answers to
    our requests), ``rtt_rejected``, ``foreign`` (answers to somebody else's request: their
    ``ts1`` is not a time we could have sent), ``deviations``, ``resets``."""

    def __init__(self, config: TimesyncConfig | None = None) -> None:
        self.config = config or TimesyncConfig()
        self.counters = dict.fromkeys(("responses", "rtt_rejected", "foreign", "deviations", "resets"), 0)
        self._samples: deque[tuple[float, float, float]] = deque(maxlen=self.config.window)  # (t, offset, rtt)
        self._rtts: deque[float] = deque(maxlen=256)  # every answer's RTT, for the statistics
        self._accepted = 0  # since the last reset
        self._deviating = 0
        self._fit: tuple[float, float, float] | None = None  # (t_ref, offset at t_ref, slope)
        self._lead = 0.0  # upper percentile of the fit's residuals (s)

    @property
    def converged(self) -> bool:
        return self._fit is not None and self._accepted >= self.config.converge_samples

    def offset_at(self, t: float) -> float | None:
        """FC − local clock (s) at local time ``t``; None before the first sample."""
        if self._fit is None:
            return None
        t_ref, a, b = self._fit
        return a + b * (t - t_ref)

    def to_local(self, fc_time: float) -> float | None:
        """Local time of an FC time stamp ``fc_time`` (s); None before the first sample.

        The fit moved up by the 98th percentile of its residuals: an FC that reads its
        clock in steps (PX4 SITL: 4 ms lockstep ticks) answers with the start of the
        current tick, 0-4 ms before the true time, and stamps its samples with tick starts
        too, so the mean fit would place every sample ~2 ms late (after its own arrival).
        With a continuous FC clock the residuals are the legs' asymmetry (~0.1 ms)."""
        if self._fit is None:
            return None
        t_ref, a, b = self._fit
        # fc = local + a + lead + b (local − t_ref), solved for local.
        return (fc_time - a - self._lead + b * t_ref) / (1.0 + b)

    def reset(self) -> None:
        if self._samples:
            self.counters["resets"] += 1
        self._samples.clear()
        self._accepted = self._deviating = 0
        self._fit = None
        self._lead = 0.0

    def on_response(self, t: float, tc1_ns: int, ts1_ns: int) -> bool:
        """An FC answer (``tc1`` its time, ``ts1`` our request's time, ns) that arrived at local
        time ``t`` (s). True when the sample was used."""
        rtt = t - ts1_ns * _NS
        if not 0.0 <= rtt <= 1.0:  # not a time we sent within the last second: not our request
            self.counters["foreign"] += 1
            return False
        self.counters["responses"] += 1
        self._rtts.append(rtt)
        if rtt > self.config.max_rtt_s:
            self.counters["rtt_rejected"] += 1
            return False
        t_mid = t - 0.5 * rtt
        offset = tc1_ns * _NS - t_mid
        if self.converged and abs(offset - self.offset_at(t_mid)) > self.config.max_deviation_s:
            self.counters["deviations"] += 1
            self._deviating += 1
            if self._deviating < self.config.max_deviations:
                return False
            self.reset()
        self._deviating = 0
        self._samples.append((t_mid, offset, rtt))
        self._accepted += 1
        self._refit()
        return True

    def _refit(self) -> None:
        s = np.asarray(self._samples)
        t_ref, off_ref = s[-1, 0], s[-1, 1]
        low = s[s[:, 2] <= np.median(s[:, 2])]
        dt, doff = low[:, 0] - t_ref, low[:, 1] - off_ref
        if len(low) >= 3 and np.ptp(dt) > 0.5:
            b, a = np.polyfit(dt, doff, 1)
        else:
            a, b = float(np.mean(doff)), 0.0
        self._fit = (float(t_ref), float(off_ref + a), float(b))
        self._lead = float(np.percentile(doff - (a + b * dt), _LEAD_PERCENTILE)) if len(low) >= 3 else 0.0

    def health(self) -> dict:
        """``converged``, ``offset_s`` (at the newest sample: local time = FC time + offset_s,
        the sign of ``ClockMap.offset``; :meth:`offset_at` is FC − local, PX4's sign),
        ``skew_ppm`` (FC clock rate − local clock rate, parts per million), ``stamp_lead_ms``
        (how much earlier than the mean fit :meth:`to_local` places FC stamps), ``samples`` (in the fit window), ``rtt_ms_median`` /
        ``rtt_ms_p99`` (over the last 256 answers), ``counters``."""
        rtt = np.asarray(self._rtts) * 1e3
        fit = self._fit
        return {
            "converged": self.converged,
            "offset_s": None if fit is None else -fit[1],
            "skew_ppm": None if fit is None else fit[2] * 1e6,
            "stamp_lead_ms": self._lead * 1e3,
            "samples": len(self._samples),
            "rtt_ms_median": float(np.median(rtt)) if len(rtt) else None,
            "rtt_ms_p99": float(np.percentile(rtt, 99)) if len(rtt) else None,
            "counters": dict(self.counters),
        }


FcClockConfig = ClockMapConfig
"""The FC's settings of the generic map (``[links.fc.decoder.clock]``)."""


class FcClock(ClockMap):
    """FC time → process clock: the TIMESYNC fit while it has converged, else the lower
    envelope of ``arrival − fc_time`` (:class:`~links.clockmap.ClockMap`, which runs all the
    time: it detects FC reboots and clock steps, and bounds the TIMESYNC mapping).

    The TIMESYNC mapping has no transport delay in it (the envelope has the smallest one
    seen), so it is the better one; it is used only where it lies within
    ``jump_threshold_s`` of the envelope's (``disagreements`` counts the other cases, e.g.
    the seconds after an FC reboot before the filter resets) and never after the arrival.
    An envelope reset resets the TIMESYNC filter too. ``source``: which map gave the last
    time (``"timesync"`` or ``"envelope"``)."""

    def __init__(self, config: ClockMapConfig | None = None, timesync: TimeSync | None = None) -> None:
        super().__init__(config)
        self.timesync = timesync
        self.disagreements = 0
        self.source = "envelope"

    def update(self, arrival: float, source_time: float) -> float:
        resets = self.resets
        mapped = super().update(arrival, source_time)
        ts = self.timesync
        if ts is None:
            return mapped
        if self.resets != resets:
            ts.reset()
        synced = ts.to_local(source_time) if ts.converged else None
        if synced is None:
            self.source = "envelope"
            return mapped
        if abs(synced - mapped) > self.config.jump_threshold_s:
            self.disagreements += 1
            self.source = "envelope"
            return mapped
        self.source = "timesync"
        return min(synced, arrival)
