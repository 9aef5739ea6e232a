"""What every link hands out: raw chunks with their arrival time and the typed
measurements decoded from them.

A link owns a device (serial port, UDP socket), reads bytes in its own thread, stamps
their arrival on the process clock and runs them through its ``Decoder``. The decoder is
a deterministic function of the sequence of (arrival time, bytes) it is fed, so a
recording of the chunks replays to exactly the same measurements (``companion replay``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

Clock = Callable[[], float]
"""The process clock: monotonic float seconds (simulated in lockstep)."""


@dataclass(frozen=True, slots=True)
class Chunk:
    """Bytes as read from ``link`` at arrival time ``t`` (process clock, s), and what they
    decoded to (``ImuSample``, ``GnssFix``, ``MagSample``, ``AttitudeSample``, link status
    messages ...), in stream order."""

    link: str
    t: float
    data: bytes
    measurements: tuple = field(default=())


class Decoder(Protocol):
    """Bytes → typed measurements; bad bytes are counted in ``counters`` and dropped."""

    counters: dict[str, int]

    def decode(self, t: float, data: bytes) -> list: ...


Sink = Callable[[Chunk], None]
"""Where a link delivers its chunks; must not block (the service puts them on a queue)."""
