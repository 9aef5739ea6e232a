"""The FC's message streams as delivered: rates per one-second window, the HIGHRES_IMU rate
the FC really sends, and when to ask for the streams again.

PX4 sends HIGHRES_IMU at most at its ``IMU_INTEG_RATE`` (250 Hz in SITL, whatever
SET_MESSAGE_INTERVAL asked for), so the delivered rate, not the requested one, is what a
per-sample buffer (the estimator's delay history) must be sized from. Pure: the caller
passes the time (the FC link's service thread) and counts arrivals (its reader thread).
"""
from __future__ import annotations

import logging
from collections import deque

import numpy as np

_log = logging.getLogger(__name__)

KINDS = ("imu", "attitude", "heartbeat")
WINDOW_S = 1.0
DELIVERED_WINDOWS = 5
"""One-second IMU rates whose median is the delivered rate."""


class StreamRates:
    """``requested``: Hz asked for per kind (``imu``, ``attitude``; 0 = left to the FC).
    A rate off by more than ``tolerance`` (relative) ``check_s`` after a request makes
    :meth:`update` ask for a new request; a delivered IMU rate below ``warn_ratio`` × the
    request is logged once per request as a WARNING naming ``IMU_INTEG_RATE``."""

    def __init__(self, requested: dict[str, float], tolerance: float, check_s: float, warn_ratio: float,
                 t0: float) -> None:
        self.requested = dict(requested)
        self.tolerance, self.check_s, self.warn_ratio = tolerance, check_s, warn_ratio
        self.totals = dict.fromkeys(KINDS, 0)  # written by the reader only
        self.rates_hz: dict[str, float] = dict.fromkeys(KINDS, 0.0)
        """Measured over the last full window."""
        self._window_totals = dict(self.totals)
        self._window_t = t0
        self._window_after_request = False
        self._request_t: float | None = None
        self._imu_rates: deque[float] = deque(maxlen=DELIVERED_WINDOWS)  # since the last request
        self.warned = False

    @property
    def imu_delivered_hz(self) -> float | None:
        """Median of the last five one-second IMU rates since the streams were last
        requested; None before the first."""
        rates = list(self._imu_rates)
        return float(np.median(rates)) if rates else None

    def count(self, kind: str) -> None:
        self.totals[kind] += 1

    def requested_now(self, now: float) -> None:
        """The streams were (re)requested at ``now``: measuring starts over."""
        self._request_t = now
        self._window_after_request = False  # the window running now began before the request
        self._imu_rates.clear()
        self.warned = False

    def update(self, now: float, connected: bool) -> list[str]:
        """Close the window if it is full; the kinds whose rate is far from the request
        (time to ask again), else []."""
        span = now - self._window_t
        if span < WINDOW_S:
            return []
        totals = dict(self.totals)
        self.rates_hz = {k: (totals[k] - self._window_totals[k]) / span for k in totals}
        after_request = self._window_after_request
        self._window_totals, self._window_t, self._window_after_request = totals, now, True
        if not (connected and after_request):
            return []
        self._imu_rates.append(self.rates_hz["imu"])
        self._check_imu()
        if self._request_t is None or now - self._request_t < self.check_s:
            return []
        return [k for k, want in self.requested.items()
                if want > 0 and abs(self.rates_hz[k] - want) > self.tolerance * want]

    def _check_imu(self) -> None:
        want, got = self.requested.get("imu", 0.0), self.imu_delivered_hz
        if (want <= 0 or got is None or self.warned or len(self._imu_rates) < DELIVERED_WINDOWS
                or got >= self.warn_ratio * want):
            return
        self.warned = True
        _log.warning("fc: HIGHRES_IMU arrives at %.0f Hz, %.0f Hz requested: PX4 sends it at most at its "
                     "IMU_INTEG_RATE parameter (250 in SITL); set IMU_INTEG_RATE >= %.0f on the FC and reboot it, "
                     "or request less (links.fc.imu_rate_hz)", got, want, want)
