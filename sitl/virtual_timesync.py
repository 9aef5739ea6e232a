"""TIMESYNC on the virtual vehicle's MAVLink links, as PX4 does it: every request
(``tc1`` = 0) is answered with the vehicle's boot clock in ns, and the vehicle asks each link
at 10 Hz itself (PX4's TIMESYNC stream) and estimates the peer's clock from the answers
with the same filter the companion uses (``links.TimeSync``), so a test can compare the
two sides' offsets as it would with PX4's ``timesync_status``."""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from links import TimeSync

from .virtual_mavlink import MavlinkInstance

PX4_TIMESYNC_HZ = 10.0


class TimesyncPeer:
    """TIMESYNC for a set of links; ``now`` is the vehicle's boot clock (s), the time base of
    its ``time_usec`` stamps."""

    def __init__(self, rate_hz: float = PX4_TIMESYNC_HZ) -> None:
        self.rate_hz = rate_hz
        self.sync: dict[str, TimeSync] = {}
        """Per link: the peer's clock, ``offset`` = peer − vehicle."""
        self._due = 0.0

    def handle(self, link: MavlinkInstance, msg, now: float) -> None:
        """A TIMESYNC that arrived on ``link``: a request is answered, an answer to our own
        request updates that link's estimate."""
        if msg.tc1 == 0:
            link.queue(mavlink.MAVLink_timesync_message(int(now * 1e9), msg.ts1))
        else:
            self.sync.setdefault(link.name, TimeSync()).on_response(now, int(msg.tc1), int(msg.ts1))

    def tick(self, links: list[MavlinkInstance], now: float) -> None:
        """Send the requests that are due (on links that have a peer, like PX4)."""
        if now < self._due or self.rate_hz <= 0:
            return
        self._due = max(self._due + 1.0 / self.rate_hz, now)
        for link in links:
            if link.peer_seen:
                link.queue(mavlink.MAVLink_timesync_message(0, int(now * 1e9)))

    def status(self) -> dict:
        return {name: sync.health() for name, sync in self.sync.items()}
