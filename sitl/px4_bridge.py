"""The companion's own devices for a real PX4 SITL: RTK NMEA and magnetometer lines made
from SIH's ground truth, and that truth logged for scoring.

PX4's SIH has a simulated GPS and magnetometer for PX4's own EKF2 but no NMEA or serial
magnetometer output. Its "display" MAVLink link (``sihsim``: PX4 port 19450 + instance,
sending to 19410 + instance) streams ``HIL_STATE_QUATERNION``, the simulated vehicle's true
state, at 25 Hz; the bridge asks for ``truth_rate_hz`` with SET_MESSAGE_INTERVAL, again
every second in which less than 80 % of that rate arrived (PX4 not up yet or rebooted, or
its start-up script's own 25 Hz setting came after the request). That message's ``time_usec`` is 0 there, so truth is stamped at
its arrival on this process's monotonic clock, the clock the service stamps with too.

Each truth sample becomes a row of ``sitl.world``'s layout; the project's sensor models
(``GnssSensor``, ``MagSensor``, with their configured rate, noise and latency) measure it at
their own rates, and the links' encoders turn the measurements into one NMEA epoch or one
``$PCMAG`` line (in ``mag_axes``), written to a pty ``latency`` after the time of validity.
The truth's own resolution is the message's: 1e-7 deg of latitude (1.1 cm) and longitude
(0.75 cm here), 1 mm of altitude.

The local ENU frame is the service's: its origin is put where the spawn point, read from
the first truth sample, is at ``spawn_xy`` on the ground (z = 0), so a trajectory that
starts above ``spawn_xy`` takes off where PX4 spawned. PX4's HEARTBEAT on the same link
gives arming and mode (logged as events and beside the truth); a crash is a ground contact
faster than ``crash_speed``. ``faults`` unplug a device as the virtual vehicle's do (times
after the first arming seen for ``after_arm``).
"""
from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from estimator.geodesy import LocalFrame
from links import MagDecoderConfig, encode_gnss_epoch, encode_mag_line
from links.frames import frd_to_flu, ned_to_enu, q_ned_frd_to_enu_flu
from links.mag import AXES

from .sensors import GnssConfig, GnssSensor, MagConfig, MagSensor
from .virtual_config import DeviceFault
from .virtual_mavlink import Px4AutoMode, Px4MainMode
from .virtual_pty import PtyDevice
from .world import ROW_SIZE, P, Q, V, W

_TRUTH_COLUMNS = 13
_REQUEST_RETRY_S = 1.0
_RATE_OK = 0.8  # of truth_rate_hz: below it the rate is asked for again
_POLL_S = 0.05


@dataclass(frozen=True)
class Px4BridgeConfig:
    """``display_port``: where PX4's display link sends (19410 + instance); ``px4_port``:
    PX4's end of it (19450 + instance), for the rate request before PX4 has spoken.
    ``spawn_xy``: ENU position (m) of PX4's spawn point in the service's frame.
    ``gnss_pty`` / ``mag_pty``: symlink paths of the devices; ``truth_out``: .npz written at
    stop (with a .json of counters and events beside it), the virtual vehicle's format with
    ``mode`` = PX4's main mode number."""

    gnss_pty: str
    mag_pty: str
    display_port: int = field(default=19410, metadata={"range": (1, 65535)})
    px4_port: int = field(default=19450, metadata={"range": (1, 65535)})
    truth_rate_hz: float = field(default=100.0, metadata={"range": (50.0, 250.0), "unit": "Hz"})
    spawn_xy: tuple[float, float] = field(default=(0.0, 0.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    mag_axes: tuple[str, str, str] = field(default=("x", "-y", "-z"), metadata={"choices": AXES})
    gnss_talker: str = field(default="GN", metadata={"choices": ("GN", "GP")})
    seed: int = field(default=0, metadata={"range": (0, 2**63 - 1)})
    # A hard landing (MPC_LAND_SPEED is 0.7 m/s) stays below this; a fall from 1 m hits at 4.4 m/s.
    crash_speed: float = field(default=2.0, metadata={"range": (0.1, 100.0), "unit": "m/s"})
    faults: tuple[DeviceFault, ...] = ()
    truth_out: str | None = None


def truth_row(msg, frame: LocalFrame) -> np.ndarray:
    """A ``sitl.world`` row (p, v, q, ω set; the rest 0) from HIL_STATE_QUATERNION."""
    row = np.zeros(ROW_SIZE)
    lla = np.array([math.radians(msg.lat * 1e-7), math.radians(msg.lon * 1e-7), msg.alt * 1e-3])
    row[P] = frame.to_enu(lla)
    row[V] = ned_to_enu(np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01)
    q = q_ned_frd_to_enu_flu(np.array(msg.attitude_quaternion, dtype=float))
    q /= np.linalg.norm(q)
    row[Q] = -q if q[0] < 0.0 else q
    row[W] = frd_to_flu(np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float))
    return row


def origin_for_spawn(lat_deg: float, lon_deg: float, height: float, spawn_xy) -> tuple[float, float, float]:
    """Geodetic origin (deg, deg, m) of the ENU frame in which the spawn point is at
    ``(spawn_xy, 0)``; the two tangent frames differ by the arc over the offset (µrad)."""
    lat, lon, h = LocalFrame.from_degrees(lat_deg, lon_deg, height).to_geodetic(
        np.array([-spawn_xy[0], -spawn_xy[1], 0.0]))
    return math.degrees(lat), math.degrees(lon), float(h)


def _mode_name(custom_mode: int) -> tuple[str, str]:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    try:
        main_name = Px4MainMode(main).name
    except ValueError:
        main_name = str(main)
    if main != Px4MainMode.AUTO or not sub:
        return main_name, ""
    try:
        return main_name, Px4AutoMode(sub).name
    except ValueError:
        return main_name, str(sub)


class Px4Bridge:
    """SIH truth in, NMEA and magnetometer lines out, truth logged. ``start``/``stop`` run it
    in a thread; ``wait_origin`` blocks until the first truth sample fixed the frame."""

    def __init__(self, gnss: GnssConfig, mag: MagConfig, config: Px4BridgeConfig,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self._gnss_config, self._mag_config = gnss, mag
        self._clock = clock
        self._t0, self._utc0 = clock(), wall_clock()
        self._body_to_mag = MagDecoderConfig(axes=config.mag_axes).matrix.T
        gnss_rng, mag_rng = np.random.default_rng(config.seed).spawn(2)
        self._rngs = {"gnss": gnss_rng, "mag": mag_rng}
        self.gnss: GnssSensor | None = None
        self.mag = MagSensor(mag, mag_rng)
        self.origin: tuple[float, float, float] | None = None
        self._origin_set = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", config.display_port))
        self.sock.setblocking(False)
        self._px4 = ("127.0.0.1", config.px4_port)
        self._mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.devices: dict[str, PtyDevice] = {}
        try:
            for name, path in (("gnss", config.gnss_pty), ("mag", config.mag_pty)):
                self.devices[name] = PtyDevice(name, Path(path))
                self.devices[name].plug()
        except BaseException:
            self._release()
            raise
        self._outbox: dict[str, collections.deque] = {name: collections.deque() for name in self.devices}
        self._next = {"gnss": 0.0, "mag": 0.0}
        self._mag_seq = 0
        self._requested_at = -math.inf
        self._window_n = 0
        self._faults_after_arm = [f for f in config.faults if f.after_arm]
        self._actions = self._schedule([f for f in config.faults if not f.after_arm], self._t0)
        self._armed = False
        self._mode: tuple[str, str] | None = None
        self._custom_mode = 0
        self._crashed = False
        self._truth = np.empty((4096, _TRUTH_COLUMNS))
        self._truth_n = 0
        self.events: list[dict] = []
        self.counters: dict[str, int] = {"truth": 0, "heartbeats": 0, "rx_bad": 0, "gnss_epochs": 0, "mag_lines": 0,
                                         "rate_requests": 0}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    # ----------------------------------------------------------------- public API

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, args=(self._stop,), name="px4-bridge", daemon=True)
        self._thread.start()

    def wait_origin(self, timeout: float) -> tuple[float, float, float]:
        """The frame's geodetic origin (deg, deg, m), once PX4's first truth sample arrived."""
        if not self._origin_set.wait(timeout):
            raise TimeoutError(f"no HIL_STATE_QUATERNION from PX4 on 127.0.0.1:{self.config.display_port} "
                               f"within {timeout:.0f} s")
        return self.origin

    def stop(self, timeout: float = 5.0) -> dict:
        """Stop the thread, write the truth log and summary, release the socket and ptys."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        return self._finish()

    def truth_log(self) -> dict[str, np.ndarray]:
        """As ``VirtualVehicle.truth_log``; ``mode`` is PX4's main mode number."""
        rows = self._truth[: self._truth_n].copy()
        return {"t": rows[:, 0], "p": rows[:, 1:4], "v": rows[:, 4:7], "q": rows[:, 7:11],
                "armed": rows[:, 11] > 0.5, "mode": rows[:, 12].astype(np.int8)}

    def run(self, stop: threading.Event | None = None) -> None:
        stop = stop or self._stop
        selector = selectors.SelectSelector()
        selector.register(self.sock, selectors.EVENT_READ)
        try:
            while not stop.is_set():
                now = self._clock()
                if now - self._requested_at >= _REQUEST_RETRY_S:
                    # Asked again while the rate measured over the last second is short of
                    # it: PX4 not up yet, rebooted, or its start-up script's own
                    # `mavlink stream -r 25` overrode an early request.
                    if self._window_n < _RATE_OK * self.config.truth_rate_hz * (now - self._requested_at):
                        self._request_rate()
                    self._requested_at, self._window_n = now, 0
                selector.select(max(0.0, min(_POLL_S, self._next_due() - now)))
                self._receive()
                self._deliver(self._clock())
        finally:
            selector.close()

    # ------------------------------------------------------------------ the loop

    def _request_rate(self) -> None:
        msg = mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
            1e6 / self.config.truth_rate_hz, 0, 0, 0, 0, 0)
        try:
            self.sock.sendto(msg.pack(self._mav), self._px4)
            self.counters["rate_requests"] += 1
        except OSError:
            pass  # PX4 not up yet (ICMP refused): asked again in a second

    def _receive(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # a previous request's ICMP error
            t = self._clock()
            self._px4 = addr
            for msg in self._parser.parse_buffer(data) or ():
                kind = msg.get_type()
                if kind == "HIL_STATE_QUATERNION":
                    self._on_truth(t, msg)
                elif kind == "HEARTBEAT" and msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                    self._on_heartbeat(t, msg)
                elif kind == "BAD_DATA":
                    self.counters["rx_bad"] += 1

    def _on_truth(self, t: float, msg) -> None:
        if self.origin is None:
            self.origin = origin_for_spawn(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, self.config.spawn_xy)
            lat, lon, h = self.origin
            gnss = dataclasses.replace(self._gnss_config, origin_lat_deg=lat, origin_lon_deg=lon, origin_height=h)
            self.gnss = GnssSensor(gnss, self._rngs["gnss"])
            self._frame = gnss.frame
            self._origin_set.set()
        row = truth_row(msg, self._frame)
        self._window_n += 1
        self.counters["truth"] += 1
        self._record(t, row)
        if not self._crashed and row[2] < 0.1 and row[5] < -self.config.crash_speed:
            self._crashed = True
            self._event(t, "crash", position=row[P].tolist(), speed=float(-row[5]))
        for name, sensor in (("gnss", self.gnss), ("mag", self.mag)):
            if t < self._next[name]:
                continue
            period = 1.0 / sensor.rate_hz
            self._next[name] = max(self._next[name] + period, t + 0.5 * period)
            m = sensor.measure(np.array([t]), row[None, :])[0]
            if name == "gnss":
                data = encode_gnss_epoch(self._utc0 + (m.t - self._t0), m.lla, int(m.fix_quality), m.satellites,
                                         m.sigma, m.velocity, self.config.gnss_talker)
            else:
                data = encode_mag_line(self._body_to_mag @ m.field, self._mag_seq)
                self._mag_seq += 1
            self._outbox[name].append((t + sensor.latency, data))

    def _on_heartbeat(self, t: float, msg) -> None:
        self.counters["heartbeats"] += 1
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed != self._armed:
            self._armed = armed
            self._event(t, "arm" if armed else "disarm")
            if armed and self._faults_after_arm:
                self._actions = sorted(self._actions + self._schedule(self._faults_after_arm, t))
                self._faults_after_arm = []
        self._custom_mode = msg.custom_mode
        mode = _mode_name(msg.custom_mode)
        if mode != self._mode:
            self._mode = mode
            self._event(t, "mode", main=mode[0], sub=mode[1])

    def _next_due(self) -> float:
        due = [q[0][0] for q in self._outbox.values() if q]
        if self._actions:
            due.append(self._actions[0][0])
        return min(due, default=math.inf)

    def _deliver(self, now: float) -> None:
        while self._actions and self._actions[0][0] <= now:
            _, action, name = self._actions.pop(0)
            device = self.devices[name]
            if action == "unplug" and device.plugged:
                device.unplug()
                self._event(now, "unplug", device=name)
            elif action == "replug" and not device.plugged:
                device.plug()
                self._event(now, "replug", device=name, slave=device.slave_name)
        for name, queue in self._outbox.items():
            device = self.devices[name]
            while queue and queue[0][0] <= now:
                device.write(queue.popleft()[1])
                self.counters["gnss_epochs" if name == "gnss" else "mag_lines"] += 1
            device.drain()

    @staticmethod
    def _schedule(faults: list[DeviceFault], t0: float) -> list[tuple[float, str, str]]:
        return sorted([(t0 + f.at_s, "unplug", f.device) for f in faults]
                      + [(t0 + f.at_s + f.duration_s, "replug", f.device) for f in faults])

    def _record(self, t: float, row: np.ndarray) -> None:
        if self._truth_n == self._truth.shape[0]:
            self._truth = np.concatenate([self._truth, np.empty_like(self._truth)])
        out = self._truth[self._truth_n]
        out[0] = t
        out[1:11] = row[0:10]
        out[11] = self._armed
        out[12] = (self._custom_mode >> 16) & 0xFF
        self._truth_n += 1

    def _event(self, t: float, kind: str, **detail) -> None:
        self.events.append({"t": t, "event": kind, **detail})

    # ------------------------------------------------------------ shutdown

    def _finish(self) -> dict:
        summary = {"origin": self.origin, "counters": self.counters, "events": self.events,
                   "devices": {name: dict(d.counters) for name, d in self.devices.items()},
                   "truth_rate_hz": self._measured_rate()}
        if self._closed:
            return summary
        self._closed = True
        if self.config.truth_out is not None:
            path = Path(self.config.truth_out)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp.npz")
            np.savez(tmp, **self.truth_log())
            os.replace(tmp, path)
            path.with_suffix(".json").write_text(json.dumps(summary, indent=1, default=str))
        self._release()
        return summary

    def _measured_rate(self) -> float | None:
        t = self._truth[: self._truth_n, 0]
        return float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 and t[-1] > t[0] else None

    def _release(self) -> None:
        self.sock.close()
        for device in self.devices.values():
            device.close()
