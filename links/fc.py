"""The flight-controller link: companion computer ↔ PX4 over MAVLink (pymavlink).

``FcLink`` owns one ``mavutil`` connection (UDP, TCP or serial; see links/fc_connection.py).
Its reader thread reads raw bytes with the connection's ``recv()`` — so the exact bytes can
be recorded, and for ``udpin`` mavutil remembers every sender (``recvfrom``) as a client our
writes go to — stamps their arrival, runs :class:`~links.fc_decoder.FcDecoder` and hands
``Chunk("fc", t, data, measurements)`` to the sink. A service thread sends our HEARTBEAT
(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID), watches the FC's heartbeat (link
lost after ``heartbeat_timeout_s``), sends TIMESYNC requests (links/timesync.py; the FC's
own requests are answered by the reader at once), asks for the IMU and attitude streams with
MAV_CMD_SET_MESSAGE_INTERVAL on first contact, after a link loss, after an FC reboot (its
clock going back) and when the rate seen is far off, and retransmits unacknowledged
commands (MAVLink command protocol: same command, ``confirmation`` + 1).

Sending (``send_rates``, ``arm``, ``start_offboard`` ...) never blocks on the FC: it
encodes, writes the datagram/bytes under one lock shared with the reader's ``recv`` and
returns whether they went out; acknowledgements arrive as ``CommandAck`` measurements and
are waited for with :meth:`FcLink.wait_ack` from start-up code, never from the control loop.

MAVSDK: not used here. MAVSDK 4.1 can share this very connection (a ``raw://`` connection
fed with ``pass_received_raw_bytes`` and written from ``subscribe_raw_bytes_to_be_sent``, under
its own component id), and its Action plugin works that way, but its Offboard plugin
re-sends the last setpoint at 20 Hz from its own thread: interleaved with ours, and still
flowing if our control loop stalls, which defeats PX4's offboard-loss failsafe. Arming and
mode changes are four COMMAND_LONGs, tracked here with the rest of the link's state.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import serial
from pymavlink.dialects.v20 import common as mavlink

from estimator.measurements import AttitudeSample, ImuSample

from .base import Chunk, Clock, Sink
from .fc_connection import MavlinkEndpoint, parse_connection
from .fc_decoder import FcDecoder, FcDecoderConfig
from .fc_messages import CommandAck, FcStatus, TimesyncRequest
from .fc_rates import StreamRates
from .forward import ForwardConfig, Forwarder
from .px4 import PX4_MODES
from .signing import advance_signing, enable_signing, load_signing_key, signing_timestamp
from .frames import flu_to_frd

_log = logging.getLogger(__name__)

LINK_NAME = "fc"
_OPEN_ERRORS = (OSError, serial.SerialException, ValueError)
_READ_SIZE = 4096  # stream reads; a UDP recv returns one whole datagram whatever is asked
_TICK_S = 0.02  # service thread period: heartbeat, link watch, rates, command retries
_FORCE_DISARM = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2 magic: disarm even in flight
_SIGNING_LINK_ID = 0  # our one link; a restart continues the stream with later (wall-clock) timestamps


@dataclass(frozen=True)
class FcLinkConfig:
    """The FC link.

    ``connection``: any form :func:`~links.fc_connection.parse_connection` accepts;
    ``baudrate`` for serial ports that do not name one. ``source_system`` /
    ``source_component``: our MAVLink ids — PX4 expects an onboard computer on the FC's own
    system id with MAV_COMP_ID_ONBOARD_COMPUTER (191). ``heartbeat_timeout_s``: the FC is lost
    after this long without its HEARTBEAT. ``imu_rate_hz`` / ``attitude_rate_hz``: HIGHRES_IMU
    and ATTITUDE_QUATERNION rates requested (0: leave the FC's own); re-requested when the
    rate measured over a second is off by more than ``rate_tolerance`` (relative), at most every
    ``rate_check_s``. A delivered IMU rate below ``imu_rate_warn_ratio`` × the request (PX4
    sends HIGHRES_IMU at most at its ``IMU_INTEG_RATE``) is logged as a warning once per
    connection; the rate as delivered is ``FcLink.imu_rate_delivered_hz``.
    ``command_retry_s`` / ``command_attempts``: a command without an ack is
    sent again after this long, this many times in all. ``reconnect_min_s``..``reconnect_max_s``:
    exponential backoff while a device cannot be opened. ``poll_s``: the reader's wait for
    data (bounds ``stop``). ``silence_reopen_s``: a serial port silent this long is reopened
    (a re-enumerated USB adapter can leave the old descriptor quiet, not failing).

    ``signing_key_file``: MAVLink 2 signing (None: off). The file holds the 32-byte secret
    key, as exactly 32 raw bytes or as 64 hex digits (e.g. ``openssl rand -hex 32 > key;
    chmod 600 key``), and must be readable by the service only: the link refuses to start
    (``SigningKeyError``, a ``ValueError`` naming the file, never the key) when it is
    missing, not a regular file, accessible by group or others, or in neither form. With a
    key, every frame sent is signed (link id 0, timestamps from the wall clock, never
    behind the newest accepted) and only frames correctly signed with it are accepted
    (``FcDecoder``; the others are counted and dropped). Only the path is configuration:
    the key itself is in no config dump, repr, health, counter, log or recording.

    ``forward``: ground-station endpoints the FC's frames are routed to and from
    (links/forward.py; none by default).
    """

    connection: str = "udpin://0.0.0.0:14540"
    baudrate: int = field(default=921600, metadata={"range": (50, 12_000_000), "unit": "Bd"})
    source_system: int = field(default=1, metadata={"range": (1, 255)})
    source_component: int = field(default=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, metadata={"range": (1, 255)})
    heartbeat_hz: float = field(default=1.0, metadata={"range": (0.1, 50.0), "unit": "Hz"})
    heartbeat_timeout_s: float = field(default=2.0, metadata={"range": (0.05, 60.0), "unit": "s"})
    imu_rate_hz: float = field(default=400.0, metadata={"range": (0.0, 2000.0), "unit": "Hz"})
    attitude_rate_hz: float = field(default=100.0, metadata={"range": (0.0, 1000.0), "unit": "Hz"})
    rate_tolerance: float = field(default=0.5, metadata={"range": (0.01, 10.0)})
    rate_check_s: float = field(default=5.0, metadata={"range": (1.0, 3600.0), "unit": "s"})
    imu_rate_warn_ratio: float = field(default=0.9, metadata={"range": (0.0, 1.0)})
    command_retry_s: float = field(default=0.5, metadata={"range": (0.01, 10.0), "unit": "s"})
    command_attempts: int = field(default=3, metadata={"range": (1, 20)})
    reconnect_min_s: float = field(default=0.1, metadata={"range": (0.001, 60.0), "unit": "s"})
    reconnect_max_s: float = field(default=5.0, metadata={"range": (0.001, 600.0), "unit": "s"})
    poll_s: float = field(default=0.05, metadata={"range": (0.001, 1.0), "unit": "s"})
    silence_reopen_s: float = field(default=5.0, metadata={"range": (0.1, 600.0), "unit": "s"})
    signing_key_file: str | None = None
    decoder: FcDecoderConfig = field(default_factory=FcDecoderConfig)
    forward: ForwardConfig = field(default_factory=ForwardConfig)

    def __post_init__(self) -> None:
        parse_connection(self.connection, self.baudrate)  # a bad string stops start-up, named
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(f"reconnect_min_s {self.reconnect_min_s} is larger than reconnect_max_s "
                             f"{self.reconnect_max_s}")

    @property
    def endpoint(self) -> MavlinkEndpoint:
        return parse_connection(self.connection, self.baudrate)

    def signing_key(self) -> bytes | None:
        """The key in ``signing_key_file`` (None without one); raises ``SigningKeyError``."""
        return None if self.signing_key_file is None else load_signing_key(self.signing_key_file)

    def make_decoder(self, signing_key: bytes | None = None) -> FcDecoder:
        """The decoder this link runs (replay builds the same one from the same config,
        which needs the key file to verify the recorded signatures): with ``signing_key``,
        else the key of ``signing_key_file`` if one is configured."""
        key = signing_key if signing_key is not None else self.signing_key()
        return FcDecoder(self.decoder, own_ids=(self.source_system, self.source_component), signing_key=key)


@dataclass
class _Pending:
    """A COMMAND_LONG waiting for its ack."""

    command: int
    params: tuple[float, ...]
    sent_t: float
    attempts: int = 1
    in_progress: bool = False


class FcLink:
    """MAVLink link to the flight controller (module docstring).

    ``counters`` (with the decoder's): ``bytes``, ``chunks``, ``opens``, ``reconnects`` (an
    open connection lost), ``open_failures``, ``decoder_errors``/``sink_errors`` (exceptions
    that escaped them; logged), ``heartbeats_sent``, ``setpoints_sent``, ``setpoints_rejected``
    (non-finite input), ``commands_sent``, ``commands_acked`` (MAV_RESULT_ACCEPTED),
    ``commands_denied`` (any other final result), ``command_retries``, ``command_timeouts``,
    ``interval_requests``, ``interval_rerequests`` (rate far off), ``link_lost``,
    ``send_dropped`` (no connection, no FC known yet, no UDP peer yet), ``write_errors``.

    ``wall_clock``: UNIX time (s), read only for signing timestamps. A configured signing
    key that cannot be used raises ``SigningKeyError`` here, before anything starts.
    """

    def __init__(self, config: FcLinkConfig, sink: Sink, clock: Clock = time.monotonic,
                 wall_clock: Clock = time.time) -> None:
        self.config = config
        self.endpoint = config.endpoint
        key = config.signing_key()
        self.decoder = config.make_decoder(key)
        self._sink = sink
        self._clock = clock
        self._wall_clock = wall_clock
        self._t0 = clock()
        self._mav = mavlink.MAVLink(None, srcSystem=config.source_system, srcComponent=config.source_component)
        self._signing = key is not None
        if key is not None:
            enable_signing(self._mav, key, _SIGNING_LINK_ID)
            _log.info("fc: MAVLink 2 signing on (key from %s)", config.signing_key_file)
        self.forwarder: Forwarder | None = None
        if config.forward.endpoints:
            self.forwarder = Forwarder(config.forward, self.send_raw, self._companion_flying, signing=key is not None)
            self.decoder.collect_frames = True
        self._conn = None
        self._io_lock = threading.Lock()  # the connection (recv and write) and the encoder's seq
        self._acks = threading.Condition()  # pending commands and ack bookkeeping
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._delay = config.reconnect_min_s
        self._last_data_t: float | None = None
        self._last_heartbeat_t: float | None = None
        self._status: FcStatus | None = None
        self._connected = False
        self._seen_clock_resets = 0
        self._pending: dict[int, list[_Pending]] = {}
        self._final_acks: dict[int, int] = {}  # command -> number of final acks seen
        self._last_result: dict[int, int] = {}
        self._ack_mark: dict[int, int] = {}  # command -> final acks seen when last sent
        self.stream_rates = StreamRates({"imu": config.imu_rate_hz, "attitude": config.attitude_rate_hz},
                                 config.rate_tolerance, config.rate_check_s, config.imu_rate_warn_ratio, self._t0)
        self._next_timesync: float | None = None
        self._counters = dict.fromkeys((
            "bytes", "chunks", "opens", "reconnects", "open_failures", "decoder_errors", "sink_errors",
            "heartbeats_sent", "setpoints_sent", "setpoints_rejected", "commands_sent", "commands_acked",
            "commands_denied", "command_retries", "command_timeouts", "interval_requests",
            "interval_rerequests", "link_lost", "send_dropped", "write_errors", "timesync_requests",
            "timesync_answered"), 0)

    # -- state --

    @property
    def counters(self) -> dict[str, int]:
        return {**self._counters, **self.decoder.counters}

    @property
    def target(self) -> tuple[int, int] | None:
        """(system, component) of the autopilot, once its first HEARTBEAT was seen."""
        return self.decoder.target

    @property
    def connected(self) -> bool:
        """The FC's HEARTBEAT was seen within ``heartbeat_timeout_s``."""
        last = self._last_heartbeat_t
        return last is not None and self._clock() - last <= self.config.heartbeat_timeout_s

    @property
    def status(self) -> FcStatus | None:
        """The FC's latest HEARTBEAT."""
        return self._status

    @property
    def armed(self) -> bool:
        s = self._status
        return s is not None and s.armed

    @property
    def mode(self) -> str | None:
        s = self._status
        return None if s is None else s.mode

    def health(self) -> dict:
        """``state`` (``no_device`` | ``waiting`` for a first heartbeat | ``connected`` |
        ``lost``), ``connection``, ``target``, ``armed``, ``mode``, ``system_status``,
        ``heartbeat_age_s``, ``last_data_age_s``, ``rates_hz``, ``imu_rate_requested_hz`` /
        ``imu_rate_delivered_hz`` (:attr:`imu_rate_delivered_hz`), ``clock_offset_s`` (local −
        FC time, of the lower envelope), ``clock_source`` (``timesync`` | ``envelope``: which
        map stamps the FC's measurements now), ``timesync`` (``TimeSync.health``:
        ``converged``, ``offset_s`` as ``clock_offset_s``, ``skew_ppm``, ``rtt_ms_median`` /
        ``rtt_ms_p99`` ...), ``signing`` (frames signed and verified), ``forward``
        (``Forwarder.health``, None without endpoints), ``counters``, ``messages`` (valid
        frames by name)."""
        now = self._clock()
        status, last_hb, last_data = self._status, self._last_heartbeat_t, self._last_data_t
        if self._conn is None:
            state = "no_device"
        elif last_hb is None:
            state = "waiting"
        else:
            state = "connected" if self.connected else "lost"
        return {
            "state": state,
            "connection": self.config.connection,
            "target": None if self.target is None else list(self.target),
            "armed": self.armed,
            "mode": None if status is None else status.mode,
            "system_status": None if status is None else status.system_status,
            "heartbeat_age_s": None if last_hb is None else now - last_hb,
            "last_data_age_s": None if last_data is None else now - last_data,
            "rates_hz": dict(self.rates_hz),
            "imu_rate_requested_hz": self.config.imu_rate_hz,
            "imu_rate_delivered_hz": self.imu_rate_delivered_hz,
            "clock_offset_s": self.decoder.clock.offset,
            "clock_source": self.decoder.clock.source,
            "timesync": self.decoder.timesync.health(),
            "signing": self._signing,
            "forward": None if self.forwarder is None else self.forwarder.health(),
            "counters": self.counters,
            "messages": dict(self.decoder.message_counts),
        }

    @property
    def rates_hz(self) -> dict[str, float]:
        """Measured over the last full second: ``imu``, ``attitude``, ``heartbeat``."""
        return self.stream_rates.rates_hz

    @property
    def imu_rate_delivered_hz(self) -> float | None:
        """HIGHRES_IMU rate the FC delivers (Hz; links/fc_rates.py), None before it is
        measured: what sizes anything kept per IMU sample (the estimator's delay history)."""
        return self.stream_rates.imu_delivered_hz

    # -- lifecycle --

    def start(self) -> None:
        """Start the reader and service threads (the connection opens in the reader)."""
        if any(t.is_alive() for t in self._threads):
            return
        self._stopping.clear()
        if self.forwarder is not None:
            self.forwarder.start()  # a forward port that cannot be bound stops the start here
        self._threads = [threading.Thread(target=self._read_loop, name="fc-reader", daemon=True),
                         threading.Thread(target=self._service_loop, name="fc-service", daemon=True)]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Stop both threads and close the connection; returns within about ``poll_s`` + 1 s."""
        self._stopping.set()
        for t in self._threads:
            t.join(timeout=self.config.poll_s + 1.0)
            if t.is_alive():
                _log.warning("fc: thread %s did not stop in time", t.name)
        if self.forwarder is not None:
            self.forwarder.stop()
        self._close()

    # -- sending (any thread, non-blocking) --

    def send_rates(self, body_rates_flu: np.ndarray, thrust_normalized: float) -> bool:
        """SET_ATTITUDE_TARGET with body rates (3,) FLU rad/s (sent FRD) and collective thrust
        0..1 (clipped), attitude ignored. False when not sent (non-finite input, no FC yet, no
        connection)."""
        w = flu_to_frd(np.asarray(body_rates_flu, dtype=float))
        thrust = float(thrust_normalized)
        if w.shape != (3,) or not (np.all(np.isfinite(w)) and math.isfinite(thrust)):
            self._counters["setpoints_rejected"] += 1
            return False
        target = self.decoder.target
        if target is None:
            return self._drop()
        msg = mavlink.MAVLink_set_attitude_target_message(
            self._time_boot_ms(), target[0], target[1], mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            (1.0, 0.0, 0.0, 0.0), float(w[0]), float(w[1]), float(w[2]), min(max(thrust, 0.0), 1.0))
        if self._send(msg):
            self._counters["setpoints_sent"] += 1
            return True
        return False

    def arm(self) -> bool:
        return self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def disarm(self, force: bool = False) -> bool:
        """Disarm; ``force`` also in flight (PX4: param2 = 21196)."""
        return self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, _FORCE_DISARM if force else 0.0)

    def set_mode(self, mode: str) -> bool:
        """MAV_CMD_DO_SET_MODE to a PX4 mode by name (``"OFFBOARD"``, ``"AUTO.LOITER"``,
        ``"POSCTL"`` ...; keys of ``PX4_MODES``): param1 the base mode with the custom-mode flag
        (and the armed flag while armed, as MAVSDK sends it: older PX4 read its absence as a
        disarm request), param2/param3 PX4's main/sub mode."""
        custom = PX4_MODES[mode]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return self._command(mavlink.MAV_CMD_DO_SET_MODE, float(base), float((custom >> 16) & 0xFF),
                             float((custom >> 24) & 0xFF))

    def start_offboard(self) -> bool:
        """OFFBOARD (PX4 accepts it only while setpoints are streaming)."""
        return self.set_mode("OFFBOARD")

    def hold(self) -> bool:
        """AUTO.LOITER."""
        return self.set_mode("AUTO.LOITER")

    def land(self) -> bool:
        """MAV_CMD_NAV_LAND here (PX4 switches to AUTO.LAND); NaN keeps yaw and position."""
        nan = float("nan")
        return self._command(mavlink.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, nan, nan, nan)

    def request_message_interval(self, msg_id: int, hz: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``msg_id`` at ``hz`` (≤ 0 stops the stream)."""
        interval_us = 1e6 / hz if hz > 0 else -1.0
        with self._acks:
            self._counters["interval_requests"] += 1
        return self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)

    def wait_ack(self, command: int, timeout: float) -> int | None:
        """Block up to ``timeout`` wall-clock seconds for the final COMMAND_ACK of ``command``
        sent after its latest send; its MAV_RESULT, MAV_RESULT_IN_PROGRESS if only progress
        arrived, None if nothing did. For start-up code, never the control loop."""
        with self._acks:
            mark = self._ack_mark.get(command, self._final_acks.get(command, 0))
            if self._acks.wait_for(lambda: self._final_acks.get(command, 0) > mark, timeout):
                return self._last_result[command]
            if any(p.in_progress for p in self._pending.get(command, ())):
                return mavlink.MAV_RESULT_IN_PROGRESS
            return None

    def _command(self, command: int, *params: float) -> bool:
        target = self.decoder.target
        if target is None:
            return self._drop()
        params = tuple(params) + (0.0,) * (7 - len(params))
        with self._acks:
            self._ack_mark[command] = self._final_acks.get(command, 0)
            self._pending.setdefault(command, []).append(_Pending(command, params, self._clock()))
            self._counters["commands_sent"] += 1
        return self._send(mavlink.MAVLink_command_long_message(target[0], target[1], command, 0, *params))

    def send_raw(self, frame: bytes) -> bool:
        """Write a whole frame as it is (a ground station's, forwarded): neither re-signed nor
        renumbered, so the FC checks its sender's signature and sequence. False when not
        written (no connection, no UDP peer yet, a write error)."""
        with self._io_lock:
            conn = self._conn
            if conn is None or (getattr(conn, "udp_server", False) and not conn.clients):
                return False
            return conn.write(frame) != -1

    def _companion_flying(self) -> bool:
        """Armed in OFFBOARD: the companion's setpoints fly the vehicle."""
        s = self._status
        return s is not None and s.armed and s.mode == "OFFBOARD"

    def _drop(self) -> bool:
        with self._io_lock:
            self._counters["send_dropped"] += 1
        return False

    def _send(self, msg) -> bool:
        """Pack and write ``msg`` (or what the callable ``msg`` builds, inside the lock: a
        time stamp in it is then taken right before the write)."""
        with self._io_lock:
            conn = self._conn
            if conn is None or (getattr(conn, "udp_server", False) and not conn.clients):
                self._counters["send_dropped"] += 1
                return False
            if self._signing:
                advance_signing(self._mav, signing_timestamp(self._wall_clock()), self.decoder.signing_timestamp)
            buf = (msg() if callable(msg) else msg).pack(self._mav)
            self._mav.seq = (self._mav.seq + 1) % 256
            if conn.write(buf) == -1:  # mavserial's failure value; sockets swallow their errors
                self._counters["write_errors"] += 1
                return False
            return True

    def _clock_ns(self) -> int:
        return int(self._clock() * 1e9)

    def _time_boot_ms(self) -> int:
        return int((self._clock() - self._t0) * 1000.0) & 0xFFFFFFFF

    # -- reader thread --

    def _read_loop(self) -> None:
        try:
            while not self._stopping.is_set():
                if self._conn is None and not self._open():
                    self._stopping.wait(self._delay)
                    self._delay = min(2.0 * self._delay, self.config.reconnect_max_s)
                elif not self._read_once():
                    self._counters["reconnects"] += 1
                    self._close()
        finally:
            self._close()

    def _open(self) -> bool:
        try:
            conn = self.endpoint.open(self.config.source_system, self.config.source_component)
        except _OPEN_ERRORS as e:
            self._counters["open_failures"] += 1
            _log.debug("fc: cannot open %s: %s", self.config.connection, e)
            return False
        with self._io_lock:
            self._conn = conn
        self._last_data_t = self._clock()
        self._counters["opens"] += 1
        _log.info("fc: opened %s", self.config.connection)
        return True

    def _close(self) -> None:
        with self._io_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except _OPEN_ERRORS:
                pass  # a vanished device may fail to close; it is gone either way

    def _read_once(self) -> bool:
        """Wait up to ``poll_s`` for bytes and deliver them; False when the device is gone."""
        conn = self._conn
        try:
            if not conn.select(self.config.poll_s):
                return not self._silent_too_long()
            with self._io_lock:
                data = conn.recv(_READ_SIZE)
        except _OPEN_ERRORS as e:
            _log.warning("fc: %s lost: %s", self.config.connection, e)
            return False
        if not data:
            # Readable but empty: a stream's peer is gone; for UDP an ICMP error, nothing more.
            return not self.endpoint.is_stream
        self._deliver(self._clock(), bytes(data))
        return True

    def _silent_too_long(self) -> bool:
        last = self._last_data_t
        silent = (self.endpoint.kind == "serial" and last is not None
                  and self._clock() - last > self.config.silence_reopen_s)
        if silent:
            _log.warning("fc: %s silent for %.1f s, reopening", self.config.connection, self.config.silence_reopen_s)
        return silent

    def _deliver(self, t: float, data: bytes) -> None:
        self._last_data_t = t
        self._delay = self.config.reconnect_min_s
        self._counters["bytes"] += len(data)
        self._counters["chunks"] += 1
        try:
            measurements = tuple(self.decoder.decode(t, data))
        except Exception:  # a decoder bug must not kill the link; counted and logged
            self._counters["decoder_errors"] += 1
            _log.exception("fc: decoder failed")
            measurements = ()
        if any(isinstance(m, TimesyncRequest) for m in measurements):
            # Answered first, with the time of the answer: the FC takes our stamp as read half
            # way through its round trip, so every delay before it counts against the sync.
            for m in measurements:
                if isinstance(m, TimesyncRequest) and self._send(
                        lambda ts1=m.ts1: mavlink.MAVLink_timesync_message(self._clock_ns(), ts1)):
                    self._counters["timesync_answered"] += 1
            measurements = tuple(m for m in measurements if not isinstance(m, TimesyncRequest))
        if self.forwarder is not None:
            self.forwarder.from_fc(self.decoder.frames)
        for m in measurements:
            if isinstance(m, ImuSample):
                self.stream_rates.count("imu")
            elif isinstance(m, AttitudeSample):
                self.stream_rates.count("attitude")
            elif isinstance(m, FcStatus):
                self.stream_rates.count("heartbeat")
                self._status, self._last_heartbeat_t = m, m.t
            elif isinstance(m, CommandAck):
                self._on_ack(m)
        try:
            self._sink(Chunk(LINK_NAME, t, data, measurements))
        except Exception:  # same for the sink
            self._counters["sink_errors"] += 1
            _log.exception("fc: sink failed")

    def _on_ack(self, ack: CommandAck) -> None:
        with self._acks:
            queue = self._pending.get(ack.command, [])
            if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                if queue:
                    queue[0].in_progress = True
                return
            if queue:
                queue.pop(0)
            self._final_acks[ack.command] = self._final_acks.get(ack.command, 0) + 1
            self._last_result[ack.command] = ack.result
            key = "commands_acked" if ack.result == mavlink.MAV_RESULT_ACCEPTED else "commands_denied"
            self._counters[key] += 1
            self._acks.notify_all()

    # -- service thread --

    def _service_loop(self) -> None:
        next_heartbeat = self._clock()
        while not self._stopping.wait(_TICK_S):
            now = self._clock()
            if now >= next_heartbeat:
                next_heartbeat = now + 1.0 / self.config.heartbeat_hz
                self._send_heartbeat()
            self._watch_link(now)
            self._send_timesync(now)
            if self.stream_rates.update(now, self._connected):
                _log.info("fc: rates far from requested (%s): requesting again", self.stream_rates.rates_hz)
                self._counters["interval_rerequests"] += 1
                self._request_streams(now)
            self._retry_commands(now)

    def _send_heartbeat(self) -> None:
        msg = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                0, 0, mavlink.MAV_STATE_ACTIVE, 3)
        if self._send(msg):
            self._counters["heartbeats_sent"] += 1

    def _send_timesync(self, now: float) -> None:
        hz = self.config.decoder.timesync.rate_hz
        if hz <= 0 or self.decoder.target is None:
            return
        due = self._next_timesync
        if due is not None and now < due:
            return
        # On the grid, not from now: the 20 ms service tick would otherwise stretch the period.
        self._next_timesync = now + 1.0 / hz if due is None or now - due > 1.0 / hz else due + 1.0 / hz
        if self._send(lambda: mavlink.MAVLink_timesync_message(0, self._clock_ns())):
            self._counters["timesync_requests"] += 1

    def _watch_link(self, now: float) -> None:
        connected = self.connected
        resets = self.decoder.counters["clock_resets"]
        if connected and not self._connected:
            _log.info("fc: FC %s connected", self.target)
            self._request_streams(now)
        elif self._connected and not connected:
            self._counters["link_lost"] += 1
            _log.warning("fc: no heartbeat for %.2f s: link lost", self.config.heartbeat_timeout_s)
        elif connected and resets != self._seen_clock_resets:
            _log.info("fc: FC clock reset (reboot?): requesting streams again")
            self._request_streams(now)
        self._connected = connected
        self._seen_clock_resets = resets

    def _request_streams(self, now: float) -> None:
        self.stream_rates.requested_now(now)
        for msg_id, hz in ((mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, self.config.imu_rate_hz),
                           (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, self.config.attitude_rate_hz)):
            if hz > 0:
                self.request_message_interval(msg_id, hz)

    def _retry_commands(self, now: float) -> None:
        target = self.decoder.target
        resend = []
        with self._acks:
            for queue in self._pending.values():
                for p in list(queue):
                    if p.in_progress or now - p.sent_t < self.config.command_retry_s:
                        continue
                    if p.attempts >= self.config.command_attempts:
                        queue.remove(p)
                        self._counters["command_timeouts"] += 1
                        continue
                    p.attempts += 1
                    p.sent_t = now
                    self._counters["command_retries"] += 1
                    resend.append(p)
        for p in resend:
            if target is not None:
                self._send(mavlink.MAVLink_command_long_message(
                    target[0], target[1], p.command, p.attempts - 1, *p.params))
