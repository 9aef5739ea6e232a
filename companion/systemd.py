"""systemd ``Type=notify`` and the watchdog, without a dependency.

The protocol is one datagram of ``KEY=VALUE`` lines to the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a leading ``@`` is the abstract namespace). Outside systemd the
variable is unset and every call is a no-op, so the service runs the same under a shell.
"""
from __future__ import annotations

import os
import socket


class Notifier:
    """``ready()``, ``status(text)``, ``stopping()`` and a rate-limited ``watchdog(t)``."""

    def __init__(self, environ: dict[str, str] | None = None):
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self._address = "\0" + address[1:] if address.startswith("@") else address
        self._socket: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        # Pet at half the interval, as sd_watchdog_enabled(3) recommends.
        self.watchdog_period_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else None
        self._last_pet = -float("inf")
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return bool(self._address)

    def _send(self, message: str) -> None:
        if not self._address:
            return
        try:
            if self._socket is None:
                self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._socket.setblocking(False)
            self._socket.sendto(message.encode(), self._address)
        except OSError:
            self.errors += 1

    def ready(self) -> None:
        self._send("READY=1")

    def status(self, text: str) -> None:
        self._send(f"STATUS={text}")

    def stopping(self) -> None:
        self._send("STOPPING=1")

    def watchdog(self, t: float) -> None:
        """Call from the control loop at every tick: a stalled loop stops petting."""
        if self.watchdog_period_s is not None and t - self._last_pet >= self.watchdog_period_s:
            self._last_pet = t
            self._send("WATCHDOG=1")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
