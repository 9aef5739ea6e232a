"""What the FC link hands out besides sensor measurements: status, acks, the FC's own
position estimate, its text messages and its TIMESYNC requests (answered by the link)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

@dataclass(frozen=True, slots=True)
class FcStatus:
    """The autopilot's HEARTBEAT. ``mode``: PX4 mode name (see :func:`px4_mode_name`) when the
    autopilot is PX4, else ``"UNKNOWN(<custom_mode>)"``. ``system_status``: MAV_STATE."""

    t: float
    armed: bool
    mode: str
    custom_mode: int
    system_status: int


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK addressed to us (or to everyone): MAV_CMD ``command``, MAV_RESULT ``result``."""

    t: float
    command: int
    result: int


@dataclass(frozen=True, slots=True)
class FcLocalPosition:
    """The FC's own local position estimate (informational): ``p`` ENU m (3,), ``v`` ENU m/s
    (3,), in the FC's local frame (origin and heading reference are the FC's)."""

    t: float
    p: np.ndarray
    v: np.ndarray


@dataclass(frozen=True, slots=True)
class FcText:
    """STATUSTEXT: MAV_SEVERITY ``severity`` (0 emergency .. 7 debug) and the text."""

    t: float
    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class TimesyncRequest:
    """A TIMESYNC request from the FC (``tc1`` = 0) that arrived at ``t``: the link answers it
    at once with its own clock and the request's ``ts1`` (FC time, ns) echoed."""

    t: float
    ts1: int
