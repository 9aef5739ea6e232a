"""The virtual vehicle: the simulated world and a PX4-like FC behind real wires, in real time.

Like PX4 SITL, it speaks MAVLink over UDP — one PX4-style MAVLink instance for the
companion (``onboard`` stream profile, sends to 127.0.0.1:14540, the offboard-API port)
and one for a GCS (``normal`` profile, sends to 127.0.0.1:14550) — and, unlike PX4 SITL,
it also plays the companion's own serial devices: the RTK receiver's NMEA epochs and the
magnetometer's ``$PCMAG`` lines on pseudo-terminals behind stable symlinks.

Pacing: ``SimVehicle`` (hovering=False, disarmed on the ground) is advanced to
``clock() - t_start`` whenever the loop wakes: at the next IMU sample's arrival, on an
incoming datagram, and at least every ``step_s`` (steps of at most one IMU period). Every measurement is turned into its
wire format when it is delivered (at its arrival time): ImuSample → HIGHRES_IMU (FRD,
``time_usec`` = FC boot time of the sample's validity; FC boot = simulation start),
AttitudeSample → ATTITUDE_QUATERNION and ATTITUDE (NED/FRD), GnssFix → one NMEA epoch on the GNSS pty,
MagSample → one ``$PCMAG`` line on the magnetometer pty (field in the sensor's axes,
``mag_axes``: FRD by default, so the link's axis mapping is exercised).

Streams follow PX4's defaults per link and SET_MESSAGE_INTERVAL on that link. HIGHRES_IMU
in particular is 50 Hz on the companion link and off on the GCS link, as PX4's onboard and
normal modes have it: a companion that wants the full 400 Hz asks for it
(SET_MESSAGE_INTERVAL 105, 2500 µs), as it must on a real PX4. LOCAL_POSITION_NED and
GLOBAL_POSITION_INT are the simulator's ground truth standing in for PX4's own EKF.

Commands (COMMAND_LONG and COMMAND_INT, each ACKed): ARM_DISARM (arming checks: on the
ground, level, not crashed, sensors ready ``arm_ready_s`` after boot; 21196 forces),
DO_SET_MODE (PX4 custom modes: OFFBOARD only while the FC's entry rule holds — PX4's: a
setpoint received within COM_OF_LOSS_T, with ``offboard_entry_time`` 0 — AUTO.LOITER =
hold, AUTO.LAND = land, AUTO.TAKEOFF; manual modes are refused, as armed PX4 refuses them
without RC; acknowledged twice as PX4 does, ACCEPTED on receipt, then the outcome),
NAV_LAND (every one accepted and logged, a repeat while landing changes nothing),
NAV_TAKEOFF, SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES;
anything else UNSUPPORTED. SET_ATTITUDE_TARGET with body rates and thrust drives the FC;
a few read-only parameters answer PARAM_REQUEST_LIST/READ; TIMESYNC is answered. The
offboard-loss failsafe is the FC model's; auto-disarm after landing (COM_DISARM_LAND) and
before take-off (COM_DISARM_PRFLT) is done here.

Signing (``signing_key_file``): both MAVLink links enforce MAVLink 2 signing as PX4 does when
it is required — everything sent is signed, and a message that is not correctly signed with
the key (unsigned, wrong key, replayed timestamp) is dropped and counted per link
(``rx_unsigned``, ``rx_bad_signature``, ``rx_replayed``; see ``sitl.virtual_mavlink``):
such a COMMAND_LONG gets no ACK, such a SET_ATTITUDE_TARGET moves nothing. The vehicle's
signing clock is ``utc_epoch_s`` plus the time since construction.

Truth for evaluation (t on this process's monotonic clock, shared with the service on
Linux; p, v ENU, q body FLU → ENU) is recorded at ``truth_rate_hz`` and written with
counters and events (arming, modes, failsafe, unplugging) when the vehicle stops.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import queue
import selectors
import shutil
import signal
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from estimator import AttitudeSample, GnssFix, ImuSample, MagSample
from links import MagDecoderConfig, encode_gnss_epoch, encode_mag_line, px4_custom_mode
from links.fc_decoder import load_signing_key
from links.frames import enu_to_ned, q_enu_flu_to_ned_frd
from links.mag import AXES

from .fc import SP_VZ, FcMode
from .vehicle import SimConfig, SimVehicle
from .virtual_mavlink import MavlinkInstance, MavlinkPortConfig, Px4AutoMode, Px4MainMode
from .virtual_pty import PtyDevice
from .world import P, Q, V

FORCE_MAGIC = 21196
"""param2 of ARM_DISARM that skips the checks (PX4's forced arm / disarm)."""

DEVICES = ("gnss", "mag")

_EPS = 1e-9
_LATENCY_RING = 1 << 16
_TRUTH_COLUMNS = 13
_TAKEOFF_GAIN = 2.0  # 1/s, climb rate per metre still to go (below the FC's vz loop, 4/s)
_TAKEOFF_TOLERANCE = 0.05  # m


@dataclass(frozen=True)
class DeviceFault:
    """``device`` unplugged at ``at_s`` (simulated time since start, or since the first
    arming with ``after_arm``: mid-flight, whenever the flight starts) for ``duration_s``."""

    device: str = field(default="gnss", metadata={"choices": DEVICES})
    at_s: float = field(default=0.0, metadata={"range": (0.0, 1e6), "unit": "s"})
    duration_s: float = field(default=1.0, metadata={"range": (0.0, 1e6), "unit": "s"})
    after_arm: bool = False


@dataclass(frozen=True)
class VirtualVehicleConfig:
    """The virtual vehicle's wires and the FC behaviour PX4 parameters would set.

    ``gnss_pty`` / ``mag_pty``: symlink paths of the devices (None: in a fresh temporary
    directory, removed at stop). ``start_position`` ENU m, ``start_yaw`` ENU rad (on the
    ground for z = 0). ``utc_epoch_s``: UNIX UTC time of the simulation start, for the
    NMEA epochs and SYSTEM_TIME (fixed, so a seed replays the same sentences).
    ``mag_axes``: the magnetometer's mounting in ``MagDecoderConfig.axes`` terms (the sensor
    axis, with sign, along body forward, left, up); the default is a chip mounted FRD, so a
    companion must configure the same axes to read it.
    ``truth_out``: .npz written at stop (with a .json of counters and events beside it);
    ``status_out``: JSON with ports and pty paths written once the vehicle is up.
    ``signing_key_file``: enforce MAVLink 2 signing with this key (module docstring; the
    file as for ``links.FcLinkConfig.signing_key_file``: 32 raw bytes or 64 hex digits,
    readable by the owner only, else the vehicle refuses to start).
    """

    companion: MavlinkPortConfig = field(default_factory=MavlinkPortConfig)
    gcs: MavlinkPortConfig = field(
        default_factory=lambda: MavlinkPortConfig(local_port=18570, remote_port=14550, profile="normal")
    )
    system_id: int = field(default=1, metadata={"range": (1, 255)})
    component_id: int = field(default=1, metadata={"range": (1, 255)})
    gnss_pty: str | None = None
    mag_pty: str | None = None
    start_position: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0),
                                                       metadata={"range": (-1e5, 1e5), "unit": "m"})
    start_yaw: float = field(default=0.0, metadata={"range": (-math.pi, math.pi), "unit": "rad"})
    seed: int = field(default=0, metadata={"range": (0, 2**63 - 1)})
    utc_epoch_s: float = field(default=1717243200.0, metadata={"range": (0.0, 4e9), "unit": "s"})
    gnss_talker: str = field(default="GN", metadata={"choices": ("GN", "GP")})
    mag_axes: tuple[str, str, str] = field(default=("x", "-y", "-z"), metadata={"choices": AXES})
    # The FC's estimator needs this long after boot before preflight checks pass.
    arm_ready_s: float = field(default=2.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    arm_max_tilt: float = field(default=math.radians(20.0), metadata={"range": (0.0, math.pi), "unit": "rad"})
    # COM_DISARM_LAND / COM_DISARM_PRFLT; 0 disables.
    disarm_land_s: float = field(default=2.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    disarm_preflight_s: float = field(default=10.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    # MIS_TAKEOFF_ALT / MPC_TKO_SPEED.
    takeoff_altitude: float = field(default=2.5, metadata={"range": (0.1, 100.0), "unit": "m"})
    takeoff_speed: float = field(default=1.0, metadata={"range": (0.1, 10.0), "unit": "m/s"})
    truth_out: str | None = None
    status_out: str | None = None
    truth_rate_hz: float = field(default=100.0, metadata={"range": (1.0, 1000.0), "unit": "Hz"})
    # Longest sleep between two advances. The loop also wakes at every IMU arrival and on
    # every datagram (a setpoint applies from the moment it is read), so one IMU period
    # loses nothing and costs half the CPU of 1 ms.
    step_s: float = field(default=0.0025, metadata={"range": (0.0002, 0.02), "unit": "s"})
    faults: tuple[DeviceFault, ...] = ()
    signing_key_file: str | None = None

    def __post_init__(self) -> None:
        MagDecoderConfig(axes=self.mag_axes)  # validates the axes


def _int(value: float, default: int = -1) -> int:
    """A command parameter as an integer (clients send NaN for "unused")."""
    return int(value) if math.isfinite(value) else default


def _as_param_float(value: float, param_type: int) -> float:
    """PARAM_VALUE's float field: PX4 sends integers byte-wise (the int32's bits)."""
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


class VirtualVehicle:
    """World + FC + sensors paced to ``clock``, on MAVLink/UDP and two ptys.

    Sockets and ptys exist from construction (``ports``, ``pty_paths``); ``run`` is the
    blocking loop, ``start``/``stop`` run it in a thread. ``clock`` must advance at the
    wall-clock rate (the loop sleeps against it). ``unplug``/``replug`` may be called from
    any thread.
    """

    def __init__(self, sim_config: SimConfig, config: VirtualVehicleConfig = VirtualVehicleConfig(),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.sim_config = sim_config
        self.config = config
        self._clock = clock
        # A key that cannot be used stops the start here, before anything is opened.
        key = None if config.signing_key_file is None else load_signing_key(config.signing_key_file)
        # Load the JIT kernels now, not in the first real-time second.
        SimVehicle(sim_config, hovering=True, position=(0.0, 0.0, 1.0)).advance(0.01)
        self.sim = SimVehicle(sim_config, seed=config.seed, position=config.start_position, yaw=config.start_yaw,
                              hovering=False)
        self._frame = sim_config.gnss.frame
        # body = M @ sensor for the decoder; M is a signed permutation, so sensor = M.T @ body.
        self._body_to_mag = MagDecoderConfig(axes=config.mag_axes).matrix.T
        self._imu_rate = sim_config.imu.rate_hz
        # (rate, latency) of each sensor: the loop wakes at their arrivals.
        self._arrival_grids = tuple((s.rate_hz, s.latency) for s in (
            sim_config.imu, sim_config.attitude, sim_config.gnss, sim_config.mag))
        self._state_due = 0.0
        self._links: list[MavlinkInstance] = []
        self._tmpdir: Path | None = None
        self.devices: dict[str, PtyDevice] = {}
        clock0 = clock()

        def unix_time() -> float:
            return config.utc_epoch_s + clock() - clock0

        try:
            for link_id, (name, port) in enumerate((("companion", config.companion), ("gcs", config.gcs))):
                self._links.append(MavlinkInstance(name, port, config.system_id, config.component_id,
                                                   signing_key=key, link_id=link_id, unix_time=unix_time))
            for name, path in (("gnss", config.gnss_pty), ("mag", config.mag_pty)):
                if path is None:
                    if self._tmpdir is None:
                        self._tmpdir = Path(tempfile.mkdtemp(prefix="virtual-vehicle-"))
                    path = self._tmpdir / name
                self.devices[name] = PtyDevice(name, Path(path))
                self.devices[name].plug()
        except BaseException:
            # A port in use or a path taken: give back what was already opened.
            self._release()
            raise
        self._faults: list[tuple[float, str, str]] = []
        self._schedule([f for f in config.faults if not f.after_arm], 0.0)
        self._faults_after_arm = [f for f in config.faults if f.after_arm]
        self._params = self._parameters()
        # Messages sent from the current state on their own schedule, in this order;
        # ``_state_due``: when the next of them is due on any link.
        self._state_streams: tuple[tuple[int, Callable], ...] = (
            (mavlink.MAVLINK_MSG_ID_HEARTBEAT, self._heartbeat),
            (mavlink.MAVLINK_MSG_ID_SYS_STATUS, self._sys_status),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, self._extended_sys_state),
            (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self._local_position),
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self._global_position),
            (mavlink.MAVLINK_MSG_ID_HOME_POSITION, self._home_position),
            (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, self._system_time),
        )
        self._state_ids = tuple(msg_id for msg_id, _ in self._state_streams)
        self._home_p = np.array(config.start_position, dtype=float)
        self._home_lla = self._frame.to_geodetic(self._home_p)
        self._gyro_frd = (0.0, 0.0, 0.0)
        self._mag_seq = 0
        # FC supervision (auto-disarm, take-off, events).
        self._takeoff_z: float | None = None
        self._armed = False
        self._mode = self._px4_mode()
        self._failsafe = False
        self._crashed = False
        self._armed_at = 0.0
        self._airborne = False
        self._landed_since: float | None = None
        self._disarm_reason: str | None = None
        # Truth log: rows [t, p (3), v (3), q (4), armed, FcMode] in a growing array (no
        # per-row Python objects for the garbage collector to walk in a long run).
        self._truth_k = 1
        self._truth = np.empty((4096, _TRUTH_COLUMNS))
        self._truth_n = 0
        self.events: list[dict] = []
        self.counters: dict = {
            "iterations": 0, "commands": {}, "commands_unsupported": {}, "commands_rejected": {},
            "setpoints": 0, "setpoints_unsupported": 0, "messages_ignored": {}, "handler_errors": {},
            "gnss_epochs": 0, "mag_lines": 0,
        }
        # Pacing: lateness of each HIGHRES_IMU sent (send time - arrival time).
        self._lateness = np.zeros(_LATENCY_RING)
        self._lateness_n = 0
        self._lateness_max = 0.0
        self._imu_arrivals: list[float] = []
        self._load_permille = 0
        self._t0: float | None = None
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._running = False
        self._closed = False
        self.summary: dict = {}

    # ----------------------------------------------------------------- public API

    @property
    def ports(self) -> dict[str, dict]:
        """Per link: the bound ``local`` port and the ``remote`` (host, port) sent to."""
        return {link.name: {"local": link.local_port, "remote": list(link.remote)} for link in self._links}

    @property
    def pty_paths(self) -> dict[str, str]:
        """Symlink path of each device (stable across unplug/replug)."""
        return {name: str(d.path) for name, d in self.devices.items()}

    def status(self) -> dict:
        """Ports, pty paths (and their current slaves), counters, pacing so far."""
        return {
            "ports": self.ports,
            "ptys": self.pty_paths,
            "pty_slaves": {name: d.slave_name for name, d in self.devices.items()},
            "system_id": self.config.system_id,
            "component_id": self.config.component_id,
            "signing": any(link.signing for link in self._links),
            "counters": self.counters,
            "links": {link.name: dict(link.counters) for link in self._links},
            "devices": {name: dict(d.counters) for name, d in self.devices.items()},
            "pacing": self._pacing(),
        }

    def start(self) -> None:
        """Run the loop in a background thread."""
        self._thread = threading.Thread(target=self.run, args=(self._stop,), name="virtual-vehicle", daemon=True)
        self._running = True
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> dict:
        """Stop the loop (thread or ``run``), write the logs, release sockets and ptys;
        returns the summary."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._finish()
        return self.summary

    def __enter__(self) -> "VirtualVehicle":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def unplug(self, device: str) -> None:
        """Pull ``device`` ("gnss" or "mag"): its pty closes and the symlink disappears."""
        self._request(self._unplug, device)

    def replug(self, device: str) -> None:
        """Plug ``device`` back: a new pty behind the same symlink path."""
        self._request(self._replug, device)

    def truth_log(self) -> dict[str, np.ndarray]:
        """Truth recorded so far: ``t`` (N,) process clock, ``p``, ``v`` (N, 3) ENU, ``q`` (N, 4)
        body FLU → ENU, ``armed`` (N,) bool, ``mode`` (N,) ``FcMode``."""
        rows = self._truth[: self._truth_n].copy()
        return {"t": rows[:, 0], "p": rows[:, 1:4], "v": rows[:, 4:7], "q": rows[:, 7:11],
                "armed": rows[:, 11] > 0.5, "mode": rows[:, 12].astype(np.int8)}

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """The real-time loop, until ``stop`` is set (or ``duration_s`` of simulated time)."""
        stop = stop or self._stop
        # select(2) takes microsecond timeouts; epoll/poll round up to whole milliseconds.
        selector = selectors.SelectSelector()
        for link in self._links:
            selector.register(link.sock, selectors.EVENT_READ)
        self._running = True
        cpu0, wall0 = time.thread_time(), time.perf_counter()
        load_cpu, load_wall = cpu0, wall0
        self._t0 = self._clock()
        try:
            while not stop.is_set():
                self._iterate()
                if duration_s is not None and self.sim.t >= duration_s:
                    break
                wall = time.perf_counter()
                if wall - load_wall >= 1.0:
                    cpu = time.thread_time()
                    self._load_permille = int(min(1000.0, 1000.0 * (cpu - load_cpu) / (wall - load_wall)))
                    load_cpu, load_wall = cpu, wall
                timeout = self._t0 + self._next_wake() - self._clock()
                if timeout > 0.0:
                    selector.select(timeout)
        finally:
            self._running = False
            selector.close()
            self.counters["cpu_s"] = time.thread_time() - cpu0
            self.counters["wall_s"] = time.perf_counter() - wall0
            self._finish()

    # ------------------------------------------------------------------ the loop

    def _iterate(self) -> None:
        self.counters["iterations"] += 1
        while True:
            try:
                fn, arg = self._requests.get_nowait()
            except queue.Empty:
                break
            fn(arg)
        self._advance(self._clock() - self._t0)
        self._supervise()
        for link in self._links:
            for msg in link.receive():
                try:
                    self._handle(link, msg)
                except Exception as e:  # noqa: BLE001 - a client's message must never stop the vehicle
                    errors = self.counters["handler_errors"]
                    errors[msg.get_type()] = errors.get(msg.get_type(), 0) + 1
                    self.counters["last_handler_error"] = repr(e)
        self._stream_state()
        for link in self._links:
            link.flush()
        if self._imu_arrivals:
            sent = self._clock() - self._t0
            for arrival in self._imu_arrivals:
                late = sent - arrival
                self._lateness[self._lateness_n % _LATENCY_RING] = late
                self._lateness_n += 1
                self._lateness_max = max(self._lateness_max, late)
            self._imu_arrivals.clear()

    def _next_wake(self) -> float:
        """Simulated time of the next wake-up: the next measurement's arrival, at most
        ``step_s`` ahead."""
        t = self.sim.t
        wake = t + self.config.step_s
        for rate, latency in self._arrival_grids:
            k = math.floor((t - latency) * rate + 1e-6) + 1
            wake = min(wake, k / rate + latency)
        return wake

    def _advance(self, now: float) -> None:
        """Simulate up to ``now``, stopping on the truth grid and at scheduled faults."""
        sim = self.sim
        rate = self.config.truth_rate_hz
        while sim.t < now - _EPS:
            target = min(now, self._truth_k / rate)
            if self._faults:
                target = min(target, max(self._faults[0][0], sim.t))
            for arrival, m in sim.advance(target):
                self._deliver(arrival, m)
            if sim.t >= self._truth_k / rate - _EPS:
                self._truth_k += 1
                self._record_truth()
                for device in self.devices.values():
                    device.drain()
            while self._faults and self._faults[0][0] <= sim.t + _EPS:
                _, action, device = self._faults.pop(0)
                (self._unplug if action == "unplug" else self._replug)(device)

    def _deliver(self, arrival: float, m) -> None:
        kind = type(m)
        if kind is ImuSample:
            self._on_imu(arrival, m)
        elif kind is AttitudeSample:
            self._on_attitude(m)
        elif kind is GnssFix:
            data = encode_gnss_epoch(self.config.utc_epoch_s + m.t, m.lla, int(m.fix_quality), m.satellites,
                                     m.sigma, m.velocity, self.config.gnss_talker)
            self.devices["gnss"].write(data)
            self.counters["gnss_epochs"] += 1
        elif kind is MagSample:
            self.devices["mag"].write(encode_mag_line(self._body_to_mag @ m.field, self._mag_seq))
            self._mag_seq += 1
            self.counters["mag_lines"] += 1

    def _on_imu(self, arrival: float, m: ImuSample) -> None:
        g, a = m.gyro, m.accel
        self._gyro_frd = (float(g[0]), -float(g[1]), -float(g[2]))
        msg = None
        tolerance = 0.5 / self._imu_rate
        for link in self._links:
            if link.due(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, m.t, tolerance):
                if msg is None:
                    gx, gy, gz = self._gyro_frd
                    msg = mavlink.MAVLink_highres_imu_message(
                        int(round(m.t * 1e6)), float(a[0]), -float(a[1]), -float(a[2]), gx, gy, gz,
                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0b111111, 0,
                    )
                link.queue(msg)
        if msg is not None:
            self._imu_arrivals.append(arrival)

    def _on_attitude(self, m: AttitudeSample) -> None:
        """The FC's attitude estimate as ATTITUDE_QUATERNION and ATTITUDE (Euler ZYX), NED/FRD,
        with the latest gyro sample as the rates."""
        tolerance = 0.5 / self.sim_config.attitude.rate_hz
        q = None
        for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE):
            msg = None
            for link in self._links:
                if link.due(msg_id, m.t, tolerance):
                    if msg is None:
                        if q is None:
                            q = q_enu_flu_to_ned_frd(m.q)
                            q = -q if q[0] < 0.0 else q
                        msg = self._attitude_message(msg_id, int(m.t * 1e3), q)
                    link.queue(msg)

    def _attitude_message(self, msg_id: int, boot_ms: int, q: np.ndarray):
        w, x, y, z = (float(v) for v in q)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mavlink.MAVLink_attitude_quaternion_message(boot_ms, w, x, y, z, *self._gyro_frd)
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return mavlink.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, *self._gyro_frd)

    def _stream_state(self) -> None:
        t = self.sim.t
        if t < self._state_due:
            return
        for msg_id, build in self._state_streams:
            msg = None
            for link in self._links:
                if link.due(msg_id, t):
                    if msg is None:
                        msg = build()
                    link.queue(msg)
        self._state_due = min(link.next_due(self._state_ids) for link in self._links)

    def _record_truth(self) -> None:
        if self._truth_n == self._truth.shape[0]:
            self._truth = np.concatenate([self._truth, np.empty_like(self._truth)])
        row = self._truth[self._truth_n]
        row[0] = self._t0 + self.sim.t
        row[1:11] = self.sim.world.state[0:10]
        row[11] = self.sim.fc.armed
        row[12] = int(self.sim.fc.mode)
        self._truth_n += 1

    # ------------------------------------------------------------ FC supervision

    def _px4_mode(self) -> tuple[int, int]:
        mode = self.sim.fc.mode
        if mode == FcMode.OFFBOARD:
            return Px4MainMode.OFFBOARD, 0
        if mode == FcMode.LAND:
            return Px4MainMode.AUTO, Px4AutoMode.LAND
        if self._takeoff_z is not None:
            return Px4MainMode.AUTO, Px4AutoMode.TAKEOFF
        return Px4MainMode.AUTO, Px4AutoMode.LOITER

    def _event(self, kind: str, **detail) -> None:
        self.events.append({"t": self._t0 + self.sim.t if self._t0 is not None else None,
                            "sim_t": self.sim.t, "event": kind, **detail})

    def _disarm(self, reason: str, force: bool = False) -> bool:
        if not self.sim.fc.disarm(force=force):
            return False
        self._disarm_reason = reason
        return True

    def _supervise(self) -> None:
        """Events and what PX4's commander adds to the FC model: auto-disarm, take-off."""
        sim, fc, cfg = self.sim, self.sim.fc, self.config
        t = sim.t
        if sim.crashed and not self._crashed:
            self._crashed = True
            self._event("crash", position=sim.world.state[P].tolist())
            self._disarm("crash", force=True)
        on_ground = sim.world.on_ground
        if fc.armed:
            if not on_ground:
                self._airborne = True
                self._landed_since = None
            elif self._landed_since is None:
                self._landed_since = t
            if self._airborne and on_ground and cfg.disarm_land_s > 0 and t - self._landed_since >= cfg.disarm_land_s:
                self._disarm("landed")
            elif not self._airborne and cfg.disarm_preflight_s > 0 and t - self._armed_at >= cfg.disarm_preflight_s:
                self._disarm("no takeoff")
        if self._takeoff_z is not None:
            # PX4's position controller slows down into the take-off altitude; here a
            # proportional climb rate for the FC's vertical-speed loop, then hold.
            remaining = self._takeoff_z - sim.world.state[2]
            if fc.mode != FcMode.HOLD or not fc.armed:
                self._takeoff_z = None
            elif remaining < _TAKEOFF_TOLERANCE:
                fc.setpoint[SP_VZ] = 0.0
                self._takeoff_z = None
            else:
                fc.setpoint[SP_VZ] = min(cfg.takeoff_speed, _TAKEOFF_GAIN * remaining)
        if fc.armed != self._armed:
            self._armed = fc.armed
            if fc.armed:
                self._event("arm")
            else:
                # The FC disarms by itself at touchdown in LAND.
                self._event("disarm", reason=self._disarm_reason or "touchdown")
            self._disarm_reason = None
        if fc.failsafe and not self._failsafe:
            self._event("failsafe", cause="offboard setpoints lost")
        self._failsafe = fc.failsafe
        mode = self._px4_mode()
        if mode != self._mode:
            self._mode = mode
            self._event("mode", main=Px4MainMode(mode[0]).name, sub=Px4AutoMode(mode[1]).name if mode[1] else "")

    def _arming_refusal(self) -> str | None:
        sim = self.sim
        if sim.crashed:
            return "crashed"
        if not sim.world.on_ground:
            return "not landed"
        _, x, y, _ = sim.world.state[Q]
        if 1.0 - 2.0 * (x * x + y * y) < math.cos(self.config.arm_max_tilt):
            return "not level"
        if sim.t < self.config.arm_ready_s:
            return "sensors not ready"
        return None

    def _schedule(self, faults: list[DeviceFault], t0: float) -> None:
        self._faults = sorted(self._faults + [(t0 + f.at_s, "unplug", f.device) for f in faults]
                              + [(t0 + f.at_s + f.duration_s, "replug", f.device) for f in faults])

    def _arm(self) -> None:
        sim = self.sim
        sim.fc.arm()
        self._schedule(self._faults_after_arm, sim.t)
        self._faults_after_arm = []
        self._armed_at = sim.t
        self._airborne = False
        self._landed_since = None
        # PX4 sets home where it arms.
        self._home_p = sim.world.state[P].copy()
        self._home_lla = self._frame.to_geodetic(self._home_p)

    def _start_takeoff(self, altitude_amsl: float) -> None:
        """Climb at ``takeoff_speed`` in hold to the altitude (AMSL m, NaN: MIS_TAKEOFF_ALT
        above home), then hold."""
        if math.isfinite(altitude_amsl):
            target = float(self._frame.to_enu(np.array([self._home_lla[0], self._home_lla[1], altitude_amsl]))[2])
        else:
            target = float(self._home_p[2]) + self.config.takeoff_altitude
        # The FC's hold mode tracks the vertical speed in SP_VZ (its LAND uses the same
        # input); ``_supervise`` sets it until the altitude is reached.
        self.sim.fc.request_hold()
        self._takeoff_z = target

    # -------------------------------------------------------- incoming MAVLink

    def _handle(self, link: MavlinkInstance, msg) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.config.system_id):
            return
        if kind == "SET_ATTITUDE_TARGET":
            self._on_attitude_target(msg)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_component not in (0, self.config.component_id):
                return
            if kind == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
            self._command(link, msg, msg.command, params)
        elif kind == "PARAM_REQUEST_LIST":
            for i in range(len(self._params)):
                link.queue(self._param_value(i))
        elif kind == "PARAM_REQUEST_READ":
            index = msg.param_index if msg.param_index >= 0 else self._param_index(msg.param_id)
            if index is not None and 0 <= index < len(self._params):
                link.queue(self._param_value(index))
        elif kind == "PARAM_SET":
            # Read-only: answering with the unchanged value is how a refused set looks.
            index = self._param_index(msg.param_id)
            if index is not None:
                link.queue(self._param_value(index))
        elif kind == "PING":
            # A ping request (no target) is answered with the same time and sequence.
            if msg.target_system == 0 and msg.target_component == 0:
                link.queue(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                now_ns = int((self._clock() - self._t0) * 1e9)
                link.queue(mavlink.MAVLink_timesync_message(now_ns, msg.ts1))
        elif kind != "HEARTBEAT":
            ignored = self.counters["messages_ignored"]
            ignored[kind] = ignored.get(kind, 0) + 1

    def _on_attitude_target(self, msg) -> None:
        mask = msg.type_mask
        rate_bits = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
        if mask & rate_bits:
            # Only the rate loop is modelled: attitude-only setpoints cannot be flown.
            self.counters["setpoints_unsupported"] += 1
            return
        self.counters["setpoints"] += 1
        self.sim.set_setpoint(np.array([msg.body_roll_rate, -msg.body_pitch_rate, -msg.body_yaw_rate]), msg.thrust)

    def _command(self, link: MavlinkInstance, msg, command: int, p: tuple) -> None:
        handler = self._command_handlers.get(command)
        followups: list = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
            bucket = self.counters["commands_unsupported"]
        else:
            result, followups = handler(self, link, p)
            bucket = self.counters["commands"]
            if result != mavlink.MAV_RESULT_ACCEPTED:
                rejected = self.counters["commands_rejected"]
                rejected[command] = rejected.get(command, 0) + 1
        bucket[command] = bucket.get(command, 0) + 1
        acks = (mavlink.MAV_RESULT_ACCEPTED, result) if command == mavlink.MAV_CMD_DO_SET_MODE else (result,)
        for ack in acks:
            link.queue(mavlink.MAVLink_command_ack_message(command, ack, 0, 0, msg.get_srcSystem(),
                                                           msg.get_srcComponent()))
        for followup in followups:
            link.queue(followup)

    def _cmd_arm_disarm(self, link, p) -> tuple[int, list]:
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self.sim.fc.armed:
                return mavlink.MAV_RESULT_ACCEPTED, []
            refusal = None if force else self._arming_refusal()
            if refusal is not None:
                self._event("arm_refused", reason=refusal)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
            self._arm()
            return mavlink.MAV_RESULT_ACCEPTED, []
        if p[0] == 0.0:
            if not self.sim.fc.armed or self._disarm("forced" if force else "command", force=force):
                return mavlink.MAV_RESULT_ACCEPTED, []
            self._event("disarm_refused", reason="in air")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        return mavlink.MAV_RESULT_DENIED, []

    def _cmd_set_mode(self, link, p) -> tuple[int, list]:
        if not _int(p[0], 0) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED, []
        main, sub = _int(p[1]), _int(p[2], 0)
        fc = self.sim.fc
        ok = False
        if main == Px4MainMode.OFFBOARD:
            ok = fc.request_offboard()
        elif main == Px4MainMode.AUTO and sub == Px4AutoMode.LOITER:
            ok = fc.request_hold()
        elif main == Px4MainMode.AUTO and sub == Px4AutoMode.LAND:
            ok = fc.request_land()
        elif main == Px4MainMode.AUTO and sub == Px4AutoMode.TAKEOFF and fc.armed:
            self._start_takeoff(math.nan)
            ok = True
        # Manual modes need RC (none here), mission/RTL are not modelled: refused like
        # a PX4 transition that is not allowed.
        if not ok:
            self._event("mode_refused", main=main, sub=sub)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_land(self, link, p) -> tuple[int, list]:
        # PX4 accepts every NAV_LAND, armed or not, and logs "Landing at current position"
        # for each; a repeat while landing changes nothing (the FC's failsafe flag stays).
        repeat = self.sim.fc.mode == FcMode.LAND
        if not repeat:
            self.sim.fc.request_land()
        self._event("land_command", repeat=repeat)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_takeoff(self, link, p) -> tuple[int, list]:
        if not self.sim.fc.armed:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        self._start_takeoff(p[6])
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_set_interval(self, link, p) -> tuple[int, list]:
        ok = math.isfinite(p[1]) and link.set_interval(_int(p[0]), p[1])
        self._state_due = 0.0
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED), []

    def _cmd_get_interval(self, link, p) -> tuple[int, list]:
        msg_id = _int(p[0])
        if msg_id < 0:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [mavlink.MAVLink_message_interval_message(msg_id, link.interval_us(msg_id))]

    def _cmd_request_message(self, link, p) -> tuple[int, list]:
        msg_id = _int(p[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]
        build = dict(self._state_streams).get(msg_id)
        if build is None:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [build()]

    def _cmd_capabilities(self, link, p) -> tuple[int, list]:
        return mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]

    _command_handlers = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_NAV_LAND: _cmd_land,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
    }

    # ---------------------------------------------------------- parameters

    def _parameters(self) -> list[tuple[str, float, int]]:
        """The read-only parameters a client may look at: (name, value, MAV_PARAM_TYPE)."""
        real, int32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        c, fc = self.config, self.sim_config.fc
        return [
            ("COM_DISARM_LAND", c.disarm_land_s, real),
            ("COM_DISARM_PRFLT", c.disarm_preflight_s, real),
            ("COM_OF_LOSS_T", fc.offboard_loss_timeout, real),
            ("MAV_COMP_ID", c.component_id, int32),
            ("MAV_SYS_ID", c.system_id, int32),
            ("MIS_TAKEOFF_ALT", c.takeoff_altitude, real),
            ("MPC_LAND_SPEED", fc.land_speed, real),
            ("MPC_TKO_SPEED", c.takeoff_speed, real),
        ]

    def _param_index(self, name: str) -> int | None:
        for i, (n, _, _) in enumerate(self._params):
            if n == name:
                return i
        return None

    def _param_value(self, i: int):
        name, value, kind = self._params[i]
        return mavlink.MAVLink_param_value_message(name.encode(), _as_param_float(value, kind), kind,
                                                   len(self._params), i)

    # ---------------------------------------------------------- outgoing state

    def _boot_ms(self) -> int:
        return int(self.sim.t * 1e3)

    def _heartbeat(self):
        fc = self.sim.fc
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        if fc.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self._crashed:
            state = mavlink.MAV_STATE_EMERGENCY
        elif fc.failsafe:
            state = mavlink.MAV_STATE_CRITICAL
        else:
            state = mavlink.MAV_STATE_ACTIVE if fc.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                 px4_custom_mode(*self._px4_mode()), state, 3)

    def _sys_status(self):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                   | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        health = sensors
        if self.sim.t < self.config.arm_ready_s:
            health &= ~mavlink.MAV_SYS_STATUS_AHRS
        if self._arming_refusal() is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        # No battery is simulated: voltage/current/remaining "not sent" (UINT16_MAX, -1, -1).
        return mavlink.MAVLink_sys_status_message(sensors, sensors, health, self._load_permille, 65535, -1, -1,
                                                  0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self):
        sim = self.sim
        if sim.world.on_ground:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif sim.fc.mode == FcMode.LAND:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        elif self._takeoff_z is not None:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def _local_position(self):
        x = self.sim.world.state
        n, e, d = enu_to_ned(x[P])
        vn, ve, vd = enu_to_ned(x[V])
        return mavlink.MAVLink_local_position_ned_message(self._boot_ms(), n, e, d, vn, ve, vd)

    def _global_position(self):
        x = self.sim.world.state
        lat, lon, h = self._frame.to_geodetic(x[P])
        vn, ve, vd = enu_to_ned(x[V])
        w, qx, qy, qz = q_enu_flu_to_ned_frd(x[Q])
        yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms(), int(round(math.degrees(lat) * 1e7)), int(round(math.degrees(lon) * 1e7)),
            int(round(h * 1e3)), int(round((x[2] - self._home_p[2]) * 1e3)),
            int(round(vn * 100.0)), int(round(ve * 100.0)), int(round(vd * 100.0)), hdg,
        )

    def _home_position(self):
        lat, lon, h = self._home_lla
        n, e, d = enu_to_ned(self._home_p)
        return mavlink.MAVLink_home_position_message(
            int(round(math.degrees(lat) * 1e7)), int(round(math.degrees(lon) * 1e7)), int(round(h * 1e3)),
            n, e, d, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(self.sim.t * 1e6),
        )

    def _system_time(self):
        return mavlink.MAVLink_system_time_message(int((self.config.utc_epoch_s + self.sim.t) * 1e6), self._boot_ms())

    def _autopilot_version(self):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        # PX4's version word: major, minor, patch, type (255 = release).
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255
        uid = (0x5349544C << 32) | (self.config.seed & 0xFFFFFFFF)  # "SITL" + seed
        return mavlink.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid)

    # ------------------------------------------------------------ devices

    def _request(self, fn: Callable[[str], None], device: str) -> None:
        if device not in self.devices:
            raise ValueError(f"unknown device {device!r}: one of {', '.join(DEVICES)}")
        if self._closed:
            return
        if self._running:
            self._requests.put((fn, device))
        else:
            fn(device)

    def _unplug(self, device: str) -> None:
        if self.devices[device].plugged:
            self.devices[device].unplug()
            self._event("unplug", device=device)

    def _replug(self, device: str) -> None:
        if not self.devices[device].plugged:
            self.devices[device].plug()
            self._event("replug", device=device, slave=self.devices[device].slave_name)

    # ------------------------------------------------------------ shutdown

    def _pacing(self) -> dict:
        n = min(self._lateness_n, _LATENCY_RING)
        recent = self._lateness[:n]
        out = {
            "imu_messages": self._lateness_n,
            "imu_lateness_max_ms": 1e3 * self._lateness_max if n else None,
            "imu_lateness_p50_ms": 1e3 * float(np.percentile(recent, 50)) if n else None,
            "imu_lateness_p99_ms": 1e3 * float(np.percentile(recent, 99)) if n else None,
            "sim_s": self.sim.t,
        }
        if "cpu_s" in self.counters and self.counters["wall_s"] > 0:
            out["cpu_fraction"] = self.counters["cpu_s"] / self.counters["wall_s"]
        return out

    def _finish(self) -> None:
        """Write the truth log and the summary (once), release sockets and ptys."""
        if self._closed or self._running:
            return
        self._closed = True
        self.summary = self.status()
        self.summary["events"] = self.events
        if self.config.truth_out is not None:
            path = Path(self.config.truth_out)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp.npz")
            np.savez(tmp, **self.truth_log())
            os.replace(tmp, path)
            path.with_suffix(".json").write_text(json.dumps(self.summary, indent=1, default=str))
        self._release()

    def _release(self) -> None:
        for link in self._links:
            link.close()
        for device in self.devices.values():
            device.close()
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)


def describe(vehicle: VirtualVehicle) -> str:
    """Human-readable lines: where to connect."""
    lines = []
    for name, port in vehicle.ports.items():
        host, remote = port["remote"]
        lines.append(f"MAVLink {name:9s} udp local 127.0.0.1:{port['local']} -> {host}:{remote}"
                     f"  (MAVSDK: udpin://{host}:{remote})")
    for name, path in vehicle.pty_paths.items():
        lines.append(f"{'GNSS NMEA' if name == 'gnss' else 'magnetometer':17s} pty {path} -> "
                     f"{vehicle.devices[name].slave_name}")
    return "\n".join(lines)


def run_vehicle(sim_config: SimConfig, config: VirtualVehicleConfig, stop: threading.Event | None = None,
                duration_s: float | None = None, out=sys.stdout) -> dict:
    """Run the virtual vehicle until SIGINT/SIGTERM, ``stop`` or ``duration_s`` (simulated s);
    prints where to connect, writes ``status_out``; returns the summary (counters, pacing,
    events)."""
    vehicle = VirtualVehicle(sim_config, config)
    # What exists now lives as long as the process: keep the collector from re-walking it.
    gc.collect()
    gc.freeze()
    stop = stop or threading.Event()
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        print(f"virtual vehicle (system {config.system_id}) running; stop with Ctrl-C", file=out)
        print(describe(vehicle), file=out, flush=True)
        if config.status_out is not None:
            path = Path(config.status_out)
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(json.dumps({"ports": vehicle.ports, "ptys": vehicle.pty_paths, "pid": os.getpid()}))
            os.replace(tmp, path)
        vehicle.run(stop, duration_s)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        vehicle.stop()
    return vehicle.summary


def add_vehicle_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options that override a ``VirtualVehicleConfig`` (see ``config_from_args``)."""
    parser.add_argument("--companion-port", type=int, default=None, help="UDP port the companion listens on (14540)")
    parser.add_argument("--companion-local-port", type=int, default=None,
                        help="vehicle's own port of that link (14580)")
    parser.add_argument("--gcs-port", type=int, default=None, help="UDP port a GCS listens on (14550)")
    parser.add_argument("--gcs-local-port", type=int, default=None, help="vehicle's own port of that link (18570)")
    parser.add_argument("--gnss-pty", default=None, metavar="PATH", help="symlink path of the GNSS pty")
    parser.add_argument("--mag-pty", default=None, metavar="PATH", help="symlink path of the magnetometer pty")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--truth-out", default=None, metavar="FILE.npz", help="truth log written at stop")
    parser.add_argument("--status-out", default=None, metavar="FILE.json", help="ports and ptys, written at start")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--signing-key-file", default=None, metavar="FILE",
                        help="enforce MAVLink 2 signing with this key (32 raw bytes or 64 hex digits, mode 600)")


def config_from_args(args: argparse.Namespace,
                     base: VirtualVehicleConfig = VirtualVehicleConfig()) -> VirtualVehicleConfig:
    """``base`` with the options of ``add_vehicle_arguments`` that were given."""
    def port(cfg: MavlinkPortConfig, remote, local) -> MavlinkPortConfig:
        changes = {k: v for k, v in (("remote_port", remote), ("local_port", local)) if v is not None}
        return replace(cfg, **changes)

    changes = {
        "companion": port(base.companion, args.companion_port, args.companion_local_port),
        "gcs": port(base.gcs, args.gcs_port, args.gcs_local_port),
    }
    for key in ("gnss_pty", "mag_pty", "seed", "truth_out", "status_out", "signing_key_file"):
        value = getattr(args, key)
        if value is not None:
            changes[key] = value
    return replace(base, **changes)


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.virtual``: the vehicle with the built-in defaults (``companion sitl
    --vehicle-only`` runs it with the project's TOML configuration)."""
    parser = argparse.ArgumentParser(prog="python -m sitl.virtual", description=main.__doc__)
    add_vehicle_arguments(parser)
    args = parser.parse_args(argv)
    summary = run_vehicle(SimConfig(), config_from_args(args), duration_s=args.duration)
    pacing = summary["pacing"]
    print(f"stopped after {pacing['sim_s']:.1f} s: cpu {100 * pacing.get('cpu_fraction', 0):.1f} %, "
          f"IMU lateness p99 {pacing['imu_lateness_p99_ms'] or 0:.2f} ms, "
          f"max {pacing['imu_lateness_max_ms'] or 0:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
