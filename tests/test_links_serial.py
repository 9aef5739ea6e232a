"""SerialLink over real pseudo-terminals, loop:// and a loopback TCP socket: delivery,
vanishing devices, reconnection at the same path, backoff, bounded stop."""
from __future__ import annotations

import os
import socket
import threading
import time
import tty

import numpy as np
import pytest

from links.base import Chunk
from links.mag import MagDecoder, encode_mag_line
from links.serial import SerialConfig, SerialLink

FAST = dict(reconnect_min_s=0.02, reconnect_max_s=0.2, read_timeout_s=0.05)


def wait_until(predicate, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class Pty:
    """A pseudo-terminal published at a stable symlink, like the virtual vehicle's ports."""

    def __init__(self, link_path: str) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tmp = f"{link_path}.tmp"
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, link_path)

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


class Collect:
    def __init__(self) -> None:
        self.chunks: list[Chunk] = []

    def __call__(self, chunk: Chunk) -> None:
        self.chunks.append(chunk)

    def fields(self) -> list[float]:
        return [m.field[0] for c in self.chunks for m in c.measurements]


@pytest.fixture
def link_path(tmp_path):
    return str(tmp_path / "mag0")


@pytest.fixture
def started():
    links = []

    def start(link: SerialLink) -> SerialLink:
        links.append(link)
        link.start()
        return link

    yield start
    for link in links:
        link.stop()


def send(pty: Pty, values) -> None:
    for v in values:
        os.write(pty.master, encode_mag_line(np.array([v, 0.0, 0.0]), int(v)))


def test_pty_delivery_then_vanish_and_reappear_at_the_same_path(link_path, started):
    pty = Pty(link_path)
    sink = Collect()
    now = [100.0]
    link = started(SerialLink("mag", SerialConfig(link_path, **FAST), MagDecoder(), sink, clock=lambda: now[0]))
    assert wait_until(lambda: link.connected)
    send(pty, range(5))
    assert wait_until(lambda: len(sink.fields()) == 5)
    assert all(c.link == "mag" and c.t == 100.0 for c in sink.chunks)
    assert b"".join(c.data for c in sink.chunks) == b"".join(encode_mag_line(np.array([v, 0, 0.0]), v) for v in range(5))
    pty.close()
    assert wait_until(lambda: not link.connected)
    assert link.counters["reconnects"] == 1
    pty = Pty(link_path)  # the device comes back (a new pty) at the same path
    assert wait_until(lambda: link.connected)
    send(pty, range(5, 8))
    assert wait_until(lambda: len(sink.fields()) == 8)
    assert sink.fields() == list(range(8))
    now[0] = 101.5
    health = link.health()
    assert health["connected"] and health["last_data_age_s"] == pytest.approx(1.5)
    c = health["counters"]
    assert c["opens"] == 2 and c["samples"] == 8 and c["bytes"] == sum(len(ch.data) for ch in sink.chunks)
    assert link.write(b"ping") and os.read(pty.master, 16) == b"ping"
    pty.close()


def test_symlink_repointed_while_the_old_pty_stays_open(link_path, started):
    old = Pty(link_path)
    sink = Collect()
    link = started(SerialLink("mag", SerialConfig(link_path, **FAST), MagDecoder(), sink))
    assert wait_until(lambda: link.connected)
    new = Pty(link_path)  # old still open but silent: only the path tells
    assert wait_until(lambda: link.counters["reconnects"] == 1 and link.connected)
    send(new, [7])
    assert wait_until(lambda: sink.fields() == [7.0])
    old.close()
    new.close()


def test_missing_device_backs_off_and_is_a_health_state(tmp_path, started, caplog):
    caplog.set_level("WARNING", logger="links.serial")
    sink = Collect()
    link = started(SerialLink("gnss", SerialConfig(str(tmp_path / "absent"), reconnect_min_s=0.05,
                                                   reconnect_max_s=0.2), MagDecoder(), sink))
    time.sleep(0.6)
    c = link.counters
    # 0.05 + 0.1 + 0.2 + 0.2 ... : a handful of attempts, not a busy loop.
    assert 2 <= c["open_failures"] <= 6
    assert link.health()["connected"] is False and link.health()["last_data_age_s"] is None
    assert link.write(b"x") is False
    assert sink.chunks == []
    # The journal says it at WARNING, with the attempt, at attempts 1, 2, 4, ... only.
    warned = [r.getMessage() for r in caplog.records if "cannot open" in r.getMessage()]
    assert warned and "absent" in warned[0] and "attempt 1," in warned[0]
    attempts = [int(m.split("attempt ")[1].split(",")[0]) for m in warned]
    assert attempts == [2**k for k in range(len(attempts))] and len(attempts) >= 2


def test_loop_url_round_trip_and_bounded_stop():
    sink = Collect()
    link = SerialLink("loop", SerialConfig("loop://", read_timeout_s=0.05), MagDecoder(), sink)
    link.start()
    try:
        assert wait_until(lambda: link.connected)
        assert link.write(encode_mag_line(np.array([3.0, 2.0, 1.0]), 0))
        assert wait_until(lambda: sink.fields() == [3.0])
    finally:
        t0 = time.monotonic()
        link.stop()
        assert time.monotonic() - t0 < 1.0
    assert not link.connected


def test_decoder_failure_is_counted_and_the_link_keeps_reading():
    class Flaky:
        counters: dict[str, int] = {}

        def __init__(self) -> None:
            self.calls = 0

        def decode(self, t, data):
            self.calls += 1
            if self.calls == 1:
                raise RuntimeError("decoder bug")
            return [data]

    sink = Collect()
    link = SerialLink("loop", SerialConfig("loop://", read_timeout_s=0.05), Flaky(), sink)
    link.start()
    try:
        assert wait_until(lambda: link.connected)
        link.write(b"a")
        assert wait_until(lambda: len(sink.chunks) == 1)
        link.write(b"b")
        assert wait_until(lambda: len(sink.chunks) == 2)
    finally:
        link.stop()
    assert sink.chunks[0].measurements == () and sink.chunks[1].measurements == (b"b",)
    assert link.counters["decoder_errors"] == 1


def test_socket_url_reads_whole_bursts_and_reconnects():
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(3.0)
    port = server.getsockname()[1]
    burst = b"".join(encode_mag_line(np.array([v, 0.0, 0.0]), v) for v in range(20))

    def serve() -> None:
        for _ in range(2):
            conn, _ = server.accept()
            time.sleep(0.1)  # pyserial discards what is buffered while it opens the socket
            conn.sendall(burst)
            time.sleep(0.2)
            conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    sink = Collect()
    link = SerialLink("tcp", SerialConfig(f"socket://127.0.0.1:{port}", **FAST), MagDecoder(), sink)
    link.start()
    try:
        assert wait_until(lambda: len(sink.fields()) == 40), (sink.fields(), link.counters)
        assert wait_until(lambda: link.counters["reconnects"] >= 1)
    finally:
        link.stop()
        thread.join(timeout=3.0)
        server.close()
    # FIONREAD on the socket: a burst arrives in a few reads, not byte pairs.
    assert link.counters["chunks"] <= 10
