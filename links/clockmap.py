"""A source's clock → the process clock, from arrival times alone (FC ``time_usec``, NMEA UTC).

Every stamped message gives ``arrival − source_time`` = offset + transport delay ≥ offset,
so the minimum over a sliding window of arrivals is the offset plus the smallest delay
seen. The FC link refines this with TIMESYNC (links/timesync.py) once that has converged.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ClockMapConfig:
    """Source time → process clock.

    ``window_s``: span of arrivals over which the lower envelope of (arrival − source time)
    is taken; long enough to contain a few least-delayed messages, short enough that clock
    drift (≤ 100 ppm: 0.2 ms over 2 s) does not matter. ``backward_tolerance_s``: source
    time may step back this much without counting as a reboot (``time_boot_ms`` is
    truncated to 1 ms and messages of different streams are not sent in timestamp order).
    ``jump_threshold_s``: an offset falling by more than this is a forward clock jump
    (transport delay cannot make it fall).
    """

    window_s: float = field(default=2.0, metadata={"range": (0.01, 60.0), "unit": "s"})
    backward_tolerance_s: float = field(default=0.05, metadata={"range": (0.0, 10.0), "unit": "s"})
    jump_threshold_s: float = field(default=0.25, metadata={"range": (0.001, 100.0), "unit": "s"})


class ClockMap:
    """Offset between a source clock and the process clock, deterministic in its inputs.

    The lower envelope of ``arrival − source_time`` over the window (a monotonic deque,
    O(1) amortised). Source time going back by more than the tolerance (reboot) or the
    offset falling by more than the jump threshold resets the map (``resets`` counts them).
    Mapped time = ``source_time`` + offset.

    Bounds, whatever the source times (jumps either way, 0, 2⁶⁴−1 µs, stuck): for arrivals
    that do not go back, a mapped time is never after its arrival and never more than
    ``window_s + backward_tolerance_s`` before it — the current sample is in the window,
    and any older offset in it is from an arrival at most ``window_s`` ago with a source
    time at most the tolerance ahead. It is clamped to the arrival: with source times far
    from zero (e.g. 2⁶⁴−1 µs ≈ 1.8·10¹³ s) ``source_time + offset`` rounds by up to a few ms
    either way.
    """

    def __init__(self, config: ClockMapConfig | None = None) -> None:
        self.config = config or ClockMapConfig()
        self.resets = 0
        self._window: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing
        self._source_max: float | None = None

    @property
    def offset(self) -> float | None:
        """Current offset (s): process time = source time + offset; None before the first sample."""
        return self._window[0][1] if self._window else None

    def update(self, arrival: float, source_time: float) -> float:
        """Add a sample (arrival on the process clock, source timestamp, both s) and return
        the process time of ``source_time``."""
        offset = arrival - source_time
        if self._source_max is not None and (
                source_time < self._source_max - self.config.backward_tolerance_s
                or (self._window and offset < self._window[0][1] - self.config.jump_threshold_s)):
            self._window.clear()
            self._source_max = None
            self.resets += 1
        window = self._window
        while window and window[-1][1] >= offset:
            window.pop()
        window.append((arrival, offset))
        while window[0][0] < arrival - self.config.window_s:
            window.popleft()
        self._source_max = source_time if self._source_max is None else max(self._source_max, source_time)
        return min(source_time + window[0][1], arrival)
