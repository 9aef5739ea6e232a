"""MAVLink routing through the companion: the FC link's frames out to ground-station
endpoints, their frames in to the FC (what mavlink-router does beside a companion; the
shipped alternative is config/mavlink-router/).

Endpoints (``[links.fc.forward].endpoints``), in the FC link's connection syntax:

| string | like mavlink-router's | does |
|---|---|---|
| ``udpout://127.0.0.1:14550`` | ``[UdpEndpoint] Mode = Normal`` | sends to that address (QGroundControl listens on 14550), takes what comes back |
| ``udpin://0.0.0.0:14551`` | ``Mode = Server`` | listens; sends to the senders heard from (at most 8, the newest kept) |
| ``tcpin://0.0.0.0:5760`` | ``TcpServerPort`` | accepts up to 8 TCP clients |
| ``tcp://host:5760`` | ``[TcpEndpoint]`` | connects out, reconnecting every ``reconnect_s`` |

FC → GCS: every frame the FC link accepts (any system or component, signed ones with
their signature, ids pymavlink does not know undecoded) goes to every endpoint — never the
frames the companion sends itself (setpoints, heartbeats), and nothing from one GCS back to
another. The FC reader only puts the frames on a bounded queue and wakes the forwarding
thread; a full queue drops (``dropped``), nothing waits.

GCS → FC: frames are passed on unchanged, so PX4 checks their signatures itself. With the
FC link signed, unsigned GCS frames (but RADIO_STATUS, ADSB_VEHICLE, COLLISION, which PX4
takes unsigned) are dropped here (``gcs_unsigned``): the GCS needs the key as well. Refused
(``gcs_refused``), because they would take the vehicle from the companion, while the
companion flies it (FC armed in OFFBOARD) unless ``allow_commands_in_flight``:
COMMAND_LONG/COMMAND_INT (but the read-only requests in :data:`READ_ONLY_COMMANDS`),
SET_MODE, PARAM_SET, MANUAL_CONTROL, RC_CHANNELS_OVERRIDE and the SET_* setpoints. Always
refused (``gcs_stream_refused``): stream-rate requests (SET_MESSAGE_INTERVAL,
REQUEST_DATA_STREAM), since PX4 applies them to the link they arrive on — the companion's,
whose IMU rate the estimator depends on.
"""
from __future__ import annotations

import logging
import os
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from .fc_connection import MavlinkEndpoint, parse_connection
from .mavlink_framing import MavlinkFramer
from .signing import PX4_UNSIGNED_ALLOWED

_log = logging.getLogger(__name__)

MAX_PEERS = 8
_DATAGRAM = 1400  # bytes per datagram sent: below an Ethernet MTU
_TCP_BUFFER = 1 << 16  # bytes waiting for a slow TCP client before its frames are dropped

READ_ONLY_COMMANDS = frozenset({
    mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION,
    mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION, mavlink.MAV_CMD_REQUEST_FLIGHT_INFORMATION,
})
"""Commands a GCS may send while the companion flies: they only ask for messages."""
_COMMANDS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT})
_IN_FLIGHT_REFUSED = frozenset({
    mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAVLINK_MSG_ID_PARAM_SET, mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE, mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
    mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
    mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
})
_STREAM_REQUESTS = frozenset({mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM})


@dataclass(frozen=True)
class ForwardConfig:
    """``endpoints``: where the FC's frames go and GCS frames come from (module docstring;
    empty: no forwarding). ``allow_commands_in_flight``: let a GCS command the vehicle while
    the companion flies it. ``queue_frames``: FC frames waiting for the forwarding thread
    before the newest are dropped. ``reconnect_s``: TCP client retry period."""

    endpoints: tuple[str, ...] = ()
    allow_commands_in_flight: bool = False
    queue_frames: int = field(default=4096, metadata={"range": (16, 1 << 20)})
    reconnect_s: float = field(default=1.0, metadata={"range": (0.05, 60.0), "unit": "s"})

    def __post_init__(self) -> None:
        for e in self.endpoints:
            if parse_endpoint(e).kind == "serial":
                raise ValueError(f"forward endpoint {e!r}: serial ports are not forwarded to (use udp/tcp)")


def parse_endpoint(text: str) -> MavlinkEndpoint:
    """A forward endpoint string (the FC connection syntax); ValueError naming it."""
    return parse_connection(text)


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    return host, int(port)


class _Peer:
    """One place frames go to and come from: a UDP address or a TCP socket, with the framer
    of what it sends (TCP is a stream; one per UDP address keeps datagrams apart too)."""

    __slots__ = ("address", "sock", "framer", "out")

    def __init__(self, address, sock: socket.socket | None, counters: dict[str, int]) -> None:
        self.address = address
        self.sock = sock
        self.framer = MavlinkFramer(counters)
        self.out = bytearray()


class Forwarder:
    """The forwarding thread and its endpoints (module docstring).

    ``to_fc``: writes a GCS frame to the FC (the FC link's ``send_raw``); ``flying``: True
    while the companion flies the vehicle; ``signing``: the FC link is signed.
    ``counters``: ``fc_frames`` (queued for the endpoints), ``dropped`` (queue full),
    ``sent_datagrams``, ``send_errors``, ``tcp_overflow`` (frames dropped for a slow TCP
    client), ``gcs_frames`` (read from endpoints), ``to_fc``, ``gcs_refused``,
    ``gcs_stream_refused``, ``gcs_unsigned``, ``gcs_write_failed``, ``peers``, and the
    framing counters of what GCSes send (``bad_crc`` ...)."""

    def __init__(self, config: ForwardConfig, to_fc: Callable[[bytes], bool], flying: Callable[[], bool],
                 signing: bool = False) -> None:
        self.config = config
        self._to_fc = to_fc
        self._flying = flying
        self._signing = signing
        self.endpoints = [parse_endpoint(e) for e in config.endpoints]
        self.counters: dict[str, int] = dict.fromkeys((
            "fc_frames", "dropped", "sent_datagrams", "send_errors", "tcp_overflow", "gcs_frames", "to_fc",
            "gcs_refused", "gcs_stream_refused", "gcs_unsigned", "gcs_write_failed", "peers"), 0)
        self._framing: dict[str, int] = {}
        self._queue: deque[bytes] = deque()
        self._wake_r: int | None = None  # a pipe the FC reader wakes the thread with, while running
        self._wake_w: int | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._sel: selectors.BaseSelector | None = None
        # endpoint index -> (listening/UDP socket or None, peers)
        self._socks: list[socket.socket | None] = []
        self._peers: list[dict] = []
        self._next_connect: list[float] = []
        self._refused_logged = False

    # -- FC side (FC reader thread; never blocks) --

    def from_fc(self, frames: list[bytes]) -> None:
        """Queue the FC's frames for every endpoint and wake the thread."""
        if not frames:
            return
        room = self.config.queue_frames - len(self._queue)
        if room < len(frames):
            self.counters["dropped"] += len(frames) - max(room, 0)
            frames = frames[:max(room, 0)]
        self._queue.extend(frames)
        self.counters["fc_frames"] += len(frames)
        self._wake()

    def _wake(self) -> None:
        fd = self._wake_w
        if fd is None:
            return  # not running: the frames wait (bounded) for the start
        try:
            os.write(fd, b"\0")
        except OSError:
            pass  # a wake-up is pending already (pipe full), or just stopped

    # -- lifecycle --

    def start(self) -> None:
        """Open the endpoints (a bind that fails raises OSError naming it) and start."""
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        try:
            for i, ep in enumerate(self.endpoints):
                self._peers.append({})
                self._next_connect.append(0.0)
                self._socks.append(self._open(i, ep))
        except OSError:
            self.stop()  # what was opened already
            raise
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name="fc-forward", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(2.0)
        for i in range(len(self._socks)):
            for peer in list(self._peers[i].values()):
                if peer.sock is not None and peer.sock is not self._socks[i]:
                    peer.sock.close()
            if self._socks[i] is not None:
                self._socks[i].close()
        self._socks.clear()
        self._peers.clear()
        self._next_connect.clear()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        fds, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), None, None
        for fd in fds:
            if fd is not None:
                os.close(fd)

    def health(self) -> dict:
        return {"endpoints": list(self.config.endpoints), "queued": len(self._queue),
                "counters": {**self.counters, **self._framing,
                             "peers": sum(len(p) for p in self._peers)}}

    # -- the thread --

    def _open(self, i: int, ep: MavlinkEndpoint) -> socket.socket | None:
        host, port = _host_port(ep.address)
        try:
            if ep.kind in ("udpin", "udpout"):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.bind((host, port) if ep.kind == "udpin" else ("0.0.0.0", 0))
                sock.setblocking(False)
                self._sel.register(sock, selectors.EVENT_READ, (i, None))
                return sock
            if ep.kind == "tcpin":
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind((host, port))
                sock.listen(MAX_PEERS)
                sock.setblocking(False)
                self._sel.register(sock, selectors.EVENT_READ, (i, "accept"))
                return sock
        except OSError as e:
            raise OSError(f"forward endpoint {ep.kind}:{ep.address}: {e.strerror or e}") from None
        return None  # tcp client: connected from the thread

    def _run(self) -> None:
        while not self._stopping.is_set():
            self._connect_clients()
            for key, events in self._sel.select(0.2):
                if key.data is None:
                    try:
                        os.read(self._wake_r, 4096)
                    except BlockingIOError:
                        pass
                    continue
                i, what = key.data
                try:
                    if what == "accept":
                        self._accept(i, key.fileobj)
                    elif events & selectors.EVENT_WRITE:
                        self._writable(i, what)
                    if events & selectors.EVENT_READ and what != "accept":
                        self._readable(i, key.fileobj, what)
                except OSError as e:
                    _log.debug("forward: endpoint %s: %s", self.config.endpoints[i], e)
                    if what not in (None, "accept"):
                        self._drop_peer(i, what)
            self._flush_queue()

    def _flush_queue(self) -> None:
        q = self._queue
        while q:
            batch = bytearray()
            while q and len(batch) + len(q[0]) <= _DATAGRAM:
                batch += q.popleft()
            if not batch:  # one frame larger than a datagram cannot be (max 280 bytes)
                batch += q.popleft()
            self._send_all(bytes(batch))

    def _send_all(self, data: bytes) -> None:
        for i, ep in enumerate(self.endpoints):
            sock = self._socks[i]
            if ep.kind == "udpout":
                self._sendto(sock, data, _host_port(ep.address))
            elif ep.kind == "udpin":
                for addr in list(self._peers[i]):
                    self._sendto(sock, data, addr)
            else:
                for peer in list(self._peers[i].values()):
                    if len(peer.out) + len(data) > _TCP_BUFFER:
                        self.counters["tcp_overflow"] += 1
                        continue
                    peer.out += data
                    self._writable(i, peer.address)

    def _sendto(self, sock: socket.socket, data: bytes, addr) -> None:
        try:
            sock.sendto(data, addr)
            self.counters["sent_datagrams"] += 1
        except OSError:  # nobody listening (ICMP refused) or a full buffer: lost, like on a radio
            self.counters["send_errors"] += 1

    def _writable(self, i: int, address) -> None:
        peer = self._peers[i].get(address)
        if peer is None:
            return
        if peer.out:
            n = peer.sock.send(peer.out)
            del peer.out[:n]
        self._sel.modify(peer.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if peer.out else 0), (i, address))

    def _accept(self, i: int, listener: socket.socket) -> None:
        sock, addr = listener.accept()
        if len(self._peers[i]) >= MAX_PEERS:
            sock.close()
            return
        self._add_stream_peer(i, sock, addr)

    def _add_stream_peer(self, i: int, sock: socket.socket, addr) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._peers[i][addr] = _Peer(addr, sock, self._framing)
        self._sel.register(sock, selectors.EVENT_READ, (i, addr))
        _log.info("forward: %s connected on %s", addr, self.config.endpoints[i])

    def _drop_peer(self, i: int, address) -> None:
        peer = self._peers[i].pop(address, None)
        if peer is not None and peer.sock is not None and peer.sock is not self._socks[i]:
            self._sel.unregister(peer.sock)
            peer.sock.close()
            self._next_connect[i] = time.monotonic() + self.config.reconnect_s

    def _connect_clients(self) -> None:
        now = time.monotonic()
        for i, ep in enumerate(self.endpoints):
            if ep.kind != "tcp" or self._peers[i] or now < self._next_connect[i]:
                continue
            self._next_connect[i] = now + self.config.reconnect_s
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.settimeout(0.05)  # a loopback/LAN connect; the thread serves nothing else meanwhile
            try:
                sock.connect(_host_port(ep.address))
            except OSError:
                sock.close()
                continue
            self._add_stream_peer(i, sock, ep.address)

    def _readable(self, i: int, sock: socket.socket, address) -> None:
        if address is None:  # a UDP socket: any sender, until it has nothing more
            while True:
                try:
                    data, addr = sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    return
                peers = self._peers[i]
                peer = peers.get(addr)
                if peer is None:
                    if len(peers) >= MAX_PEERS:
                        peers.pop(next(iter(peers)))  # the oldest sender makes room
                    peer = peers[addr] = _Peer(addr, None, self._framing)
                self._from_gcs(peer.framer.feed(data))
        data = sock.recv(65536)
        if not data:
            raise OSError("closed by the peer")
        self._from_gcs(self._peers[i][address].framer.feed(data))

    def _from_gcs(self, frames) -> None:
        c = self.counters
        for msg, frame in frames:
            c["gcs_frames"] += 1
            msg_id = msg.get_msgId() if msg is not None else None
            unsigned = frame[0] != mavlink.PROTOCOL_MARKER_V2 or not frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
            if self._signing and unsigned and msg_id not in PX4_UNSIGNED_ALLOWED:
                c["gcs_unsigned"] += 1
                continue
            command = msg.command if msg_id in _COMMANDS else None
            if msg_id in _STREAM_REQUESTS or command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                c["gcs_stream_refused"] += 1
                continue
            if (not self.config.allow_commands_in_flight and self._flying()
                    and (msg_id in _IN_FLIGHT_REFUSED or (command is not None and command not in READ_ONLY_COMMANDS))):
                c["gcs_refused"] += 1
                if not self._refused_logged:
                    self._refused_logged = True
                    _log.warning("forward: a GCS command (%s) refused while the companion flies "
                                 "(links.fc.forward.allow_commands_in_flight)", msg.get_type())
                continue
            if self._to_fc(frame):
                c["to_fc"] += 1
            else:
                c["gcs_write_failed"] += 1
