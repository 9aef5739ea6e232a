"""Simulated serial devices for the virtual vehicle: pseudo-terminals behind stable paths.

A ``PtyDevice`` is what a USB serial device looks like to the companion: a tty at a path
that stays the same (like ``/dev/serial/by-id/...``), here a symlink to the current pty
slave. The vehicle writes the device's output to the pty master; the reader opens the
symlink with pyserial like any serial port.

Unplugging closes the master (a reader with the port open sees it fail: EIO / no data)
and removes the symlink (reopening fails); plugging back creates a new pty and points the
same symlink at it, so a reader's reconnect logic is exercised as with a real cable.

A UART that nobody listens to loses its bytes; a pty instead buffers them for a reader
that opens it later. The vehicle keeps a slave descriptor of its own open (so the pty does
not hang up between readers) and, when the buffer is full because nobody reads, discards
what is queued (``bytes_flushed``) instead of blocking: a reader never gets stale lines
from before it opened the port, at most one buffer's worth.
"""
from __future__ import annotations

import array
import fcntl
import os
import termios
import tty
from pathlib import Path


class PtyDevice:
    """A pseudo-terminal published at ``path`` (a symlink to the slave). Not thread-safe:
    one thread (the vehicle loop) plugs, unplugs and writes."""

    def __init__(self, name: str, path: Path) -> None:
        self.name = name
        self.path = Path(path)
        self.counters: dict[str, int] = {
            "writes": 0, "bytes_written": 0, "bytes_dropped": 0, "bytes_flushed": 0, "bytes_received": 0,
            "plugs": 0, "unplugs": 0,
        }
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_name: str | None = None

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def fileno(self) -> int | None:
        """The master descriptor (readable when the reader writes to the port), None unplugged."""
        return self._master

    def plug(self) -> None:
        """Create a new pty and point ``path`` at its slave (atomically replacing a stale link)."""
        if self.plugged:
            return
        if self.path.exists() and not self.path.is_symlink():
            raise FileExistsError(f"{self.path} exists and is not a symlink; refusing to replace it")
        master, slave = os.openpty()
        # Raw: no echo back into the master, no CR/LF translation of the NMEA line ends.
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_name = os.ttyname(slave)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        if tmp.is_symlink():
            tmp.unlink()
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.path)
        self.counters["plugs"] += 1

    def unplug(self) -> None:
        """Close the pty (the reader sees the device vanish) and remove the symlink."""
        if not self.plugged:
            return
        if self.path.is_symlink() and os.readlink(self.path) == self.slave_name:
            self.path.unlink()
        for fd in (self._master, self._slave):
            os.close(fd)
        self._master = self._slave = None
        self.slave_name = None
        self.counters["unplugs"] += 1

    def write(self, data: bytes) -> bool:
        """Queue ``data`` for the reader; False (bytes counted as dropped) when unplugged or
        when nobody has drained the port for a whole buffer."""
        if self._master is None:
            self.counters["bytes_dropped"] += len(data)
            return False
        try:
            n = os.write(self._master, data)
        except OSError:  # EAGAIN: the queue is full
            n = 0
        if n < len(data):
            # Nobody is reading: throw away what is queued (it would be stale) and keep
            # the newest bytes, as a UART without a listener would.
            queued = array.array("i", [0])
            fcntl.ioctl(self._slave, termios.FIONREAD, queued)
            termios.tcflush(self._slave, termios.TCIFLUSH)
            self.counters["bytes_flushed"] += queued[0]
            try:
                n = os.write(self._master, data)
            except OSError:
                n = 0
            self.counters["bytes_dropped"] += len(data) - n
        self.counters["writes"] += 1
        self.counters["bytes_written"] += n
        return n == len(data)

    def drain(self) -> None:
        """Read and discard whatever the reader wrote to the device (counted)."""
        if self._master is None:
            return
        while True:
            try:
                chunk = os.read(self._master, 4096)
            except (BlockingIOError, OSError):
                return
            if not chunk:
                return
            self.counters["bytes_received"] += len(chunk)

    def close(self) -> None:
        self.unplug()
