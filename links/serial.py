"""Serial ports by pyserial URL, read in a thread, reopened with backoff when they vanish.

A ``SerialLink`` owns one port: ``/dev/serial/by-id/...``, ``/dev/ttyUSB0``, ``/dev/pts/N``
or a symlink to a pseudo-terminal (the virtual vehicle's GNSS/mag ports), ``socket://host:port``
(ser2net, a TCP serial bridge), ``loop://`` (tests). Its daemon thread waits for bytes, stamps
their arrival on the process clock, runs them through the link's ``Decoder`` and hands the
``Chunk`` to the sink.

A device that goes away (USB unplugged, the pty's other side closed, the path removed or
pointing at another device, a socket closed) is a health state: the link closes the port,
counts it, and tries to reopen the same URL with exponential backoff between
``reconnect_min_s`` and ``reconnect_max_s`` (reset once data flows again), without
disturbing anything else. While the device is missing the thread only sleeps. Opening
flushes what the device had buffered (pyserial does, for ttys and sockets alike), so bytes
from before a (re)connection are never delivered with a fresh arrival time.
"""
from __future__ import annotations

import fcntl
import io
import logging
import os
import struct
import termios
import threading
import time
from dataclasses import dataclass, field

import serial

from .base import Chunk, Clock, Decoder, Sink

_log = logging.getLogger(__name__)

_PORT_ERRORS = (serial.SerialException, OSError, ValueError)
"""What pyserial raises for a missing, vanished or misbehaving device."""


@dataclass(frozen=True)
class SerialConfig:
    """One serial port.

    ``url``: a device path or any pyserial URL (``socket://host:port``, ``loop://``); the
    default is the first USB CDC-ACM port (a u-blox receiver's USB), set it per device.
    ``read_timeout_s`` bounds how long the reader waits for a first byte before it checks
    that the device path still names the opened device (and how long ``stop`` takes).
    ``write_timeout_s`` bounds ``SerialLink.write``. ``exclusive``: lock the port so a second
    process cannot read it (POSIX devices).
    """

    url: str = "/dev/ttyACM0"
    baudrate: int = field(default=115200, metadata={"range": (50, 12_000_000), "unit": "Bd"})
    reconnect_min_s: float = field(default=0.1, metadata={"range": (0.001, 60.0), "unit": "s"})
    reconnect_max_s: float = field(default=5.0, metadata={"range": (0.001, 600.0), "unit": "s"})
    read_size: int = field(default=4096, metadata={"range": (1, 1 << 20), "unit": "B"})
    read_timeout_s: float = field(default=0.1, metadata={"range": (0.001, 10.0), "unit": "s"})
    write_timeout_s: float = field(default=0.05, metadata={"range": (0.0, 10.0), "unit": "s"})
    exclusive: bool = True

    def __post_init__(self) -> None:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s {self.reconnect_min_s} is larger than reconnect_max_s {self.reconnect_max_s}"
            )

    @property
    def is_path(self) -> bool:
        """True for a filesystem device path (not a ``scheme://`` URL)."""
        return "://" not in self.url


def _available(port: serial.SerialBase) -> int:
    """Bytes ready to read without blocking. FIONREAD on the descriptor covers ttys and
    sockets alike (pyserial's socket ``in_waiting`` only says 0 or 1); ports without one
    (``loop://``) answer ``in_waiting``."""
    try:
        fd = port.fileno()
    except (AttributeError, io.UnsupportedOperation):
        return port.in_waiting
    return struct.unpack("I", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]


def _identity(path: str) -> tuple[int, int, int]:
    """What a path currently names (following symlinks): device, inode, device number."""
    st = os.stat(path)
    return st.st_dev, st.st_ino, st.st_rdev


class SerialLink:
    """Reader thread + reconnection around one serial port (see the module docstring).

    ``counters``: ``bytes``, ``chunks``, ``opens`` (successful opens), ``reconnects``
    (times an open device was lost), ``open_failures``, ``write_errors``,
    ``decoder_errors``/``sink_errors`` (exceptions that escaped them; logged), plus the
    decoder's own counters.
    """

    def __init__(self, name: str, config: SerialConfig, decoder: Decoder, sink: Sink,
                 clock: Clock = time.monotonic) -> None:
        self.name = name
        self.config = config
        self.decoder = decoder
        self._sink = sink
        self._clock = clock
        self._port: serial.SerialBase | None = None
        self._port_id: tuple[int, int, int] | None = None
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._delay = config.reconnect_min_s
        self._failed_opens = 0  # in a row, for the journal
        self._last_data_t: float | None = None
        self._counters = {k: 0 for k in (
            "bytes", "chunks", "opens", "reconnects", "open_failures", "write_errors", "decoder_errors",
            "sink_errors",
        )}

    @property
    def connected(self) -> bool:
        return self._port is not None

    @property
    def counters(self) -> dict[str, int]:
        return {**self._counters, **self.decoder.counters}

    def health(self) -> dict:
        """``connected``, ``last_data_age_s`` (None before any data) and ``counters``."""
        last = self._last_data_t
        return {
            "connected": self.connected,
            "last_data_age_s": None if last is None else self._clock() - last,
            "counters": self.counters,
        }

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name=f"serial-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the reader and close the port; returns within about ``read_timeout_s`` + 1 s."""
        self._stopping.set()
        with self._lock:
            if self._port is not None and hasattr(self._port, "cancel_read"):
                self._port.cancel_read()
        if self._thread is not None:
            self._thread.join(timeout=self.config.read_timeout_s + 1.0)
            if self._thread.is_alive():
                _log.warning("%s: reader thread did not stop in time", self.name)
        self._close()

    def write(self, data: bytes) -> bool:
        """Send ``data``; False (and counted) when not connected or the write fails or times
        out (``write_timeout_s``), never raises."""
        with self._lock:
            port = self._port
            if port is None:
                return False
            try:
                port.write(data)
                return True
            except _PORT_ERRORS as e:
                self._counters["write_errors"] += 1
                _log.debug("%s: write failed: %s", self.name, e)
                return False

    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                if self._port is None and not self._open():
                    self._backoff()
                elif not self._read_once():
                    self._counters["reconnects"] += 1
                    self._close()
                    self._backoff()
        finally:
            self._close()

    def _backoff(self) -> None:
        self._stopping.wait(self._delay)
        self._delay = min(2.0 * self._delay, self.config.reconnect_max_s)

    def _open(self) -> bool:
        c = self.config
        try:
            port = serial.serial_for_url(
                c.url, baudrate=c.baudrate, timeout=c.read_timeout_s, write_timeout=c.write_timeout_s,
                exclusive=c.exclusive,
            )
            port_id = _identity(c.url) if c.is_path else None
        except _PORT_ERRORS as e:
            self._counters["open_failures"] += 1
            self._failed_opens += 1
            # The operator's journal: a missing or denied device is said at once, then at
            # attempts 2, 4, 8, ... (retries go on every <= reconnect_max_s; a flood would hide the rest).
            if self._failed_opens & (self._failed_opens - 1) == 0:
                _log.warning("%s: cannot open %s (attempt %d, retrying every <= %g s): %s", self.name, c.url,
                             self._failed_opens, c.reconnect_max_s, e)
            return False
        with self._lock:
            self._port, self._port_id = port, port_id
        self._counters["opens"] += 1
        _log.info("%s: opened %s%s", self.name, c.url,
                  f" after {self._failed_opens} failed attempt(s)" if self._failed_opens else "")
        self._failed_opens = 0
        return True

    def _close(self) -> None:
        with self._lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except _PORT_ERRORS:
                pass  # closing a vanished device may fail; it is gone either way

    def _read_once(self) -> bool:
        """Wait for bytes and deliver them; False when the device is gone."""
        port = self._port
        try:
            data = port.read(1)
            if data:
                ready = _available(port)
                if ready:
                    data += port.read(min(ready, self.config.read_size - 1))
        except _PORT_ERRORS as e:
            _log.warning("%s: %s lost: %s", self.name, self.config.url, e)
            return False
        if not data:
            return self._still_there()
        self._deliver(self._clock(), data)
        return True

    def _still_there(self) -> bool:
        """After a quiet read: does the path still name the device we opened? (A replaced
        symlink or a re-plugged adapter may leave the old descriptor silent, not failing.)"""
        if not self.config.is_path:
            return True
        try:
            same = _identity(self.config.url) == self._port_id
        except OSError:
            same = False
        if not same:
            _log.warning("%s: %s no longer names the opened device", self.name, self.config.url)
        return same

    def _deliver(self, t: float, data: bytes) -> None:
        self._last_data_t = t
        self._delay = self.config.reconnect_min_s
        self._counters["bytes"] += len(data)
        self._counters["chunks"] += 1
        try:
            measurements = tuple(self.decoder.decode(t, data))
        except Exception:  # a decoder bug must not kill the link; it is counted and logged
            self._counters["decoder_errors"] += 1
            _log.exception("%s: decoder failed", self.name)
            measurements = ()
        try:
            self._sink(Chunk(self.name, t, data, measurements))
        except Exception:  # same for the sink
            self._counters["sink_errors"] += 1
            _log.exception("%s: sink failed", self.name)
