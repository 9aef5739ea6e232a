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
a few read-only parameters answer PARAM_REQUEST_LIST/READ; TIMESYNC is answered, and asked at
10 Hz like PX4 (``sitl.virtual_timesync``). The offboard-loss failsafe is the FC model's;
auto-disarm after landing (COM_DISARM_LAND) and before take-off (COM_DISARM_PRFLT) is done here.

Signing (``signing_key_file``): both MAVLink links enforce MAVLink 2 signing as PX4 does when
it is required — everything sent is signed, and a message that is not correctly signed with
the key (unsigned, wrong key, replayed timestamp) is dropped and counted per link
(``rx_unsigned``, ``rx_bad_signature``, ``rx_replayed``; see ``sitl.virtual_mavlink``):
such a COMMAND_LONG gets no ACK, such a SET_ATTITUDE_TARGET moves nothing. The vehicle's
signing clock is ``utc_epoch_s`` plus the time since construction.

The parts, by concern: ``virtual_config`` (this configuration, device faults, command-line
options), ``virtual_commands`` (incoming MAVLink: setpoints, commands, parameters),
``virtual_commander`` (what PX4's commander adds: modes, arming checks, auto-disarm,
take-off), ``virtual_telemetry`` (outgoing messages and their streams), ``virtual_mavlink``
(one PX4-like MAVLink instance on UDP), ``virtual_pty`` (the serial devices); this module
holds the real-time loop, the truth log and the process entry.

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
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from estimator import AttitudeSample, GnssFix, ImuSample, MagSample
from links import MagDecoderConfig, encode_gnss_epoch, encode_mag_line
from links import load_signing_key

from .vehicle import SimConfig, SimVehicle
from .virtual_commander import CommanderMixin
from .virtual_commands import CommandsMixin
from .virtual_config import DEVICES, DeviceFault, VirtualVehicleConfig, add_vehicle_arguments, config_from_args
from .virtual_mavlink import MavlinkInstance
from .virtual_pty import PtyDevice
from .virtual_timesync import TimesyncPeer
from .virtual_telemetry import TelemetryMixin

__all__ = ["DEVICES", "DeviceFault", "VirtualVehicle", "VirtualVehicleConfig", "add_vehicle_arguments",
           "config_from_args", "describe", "main", "run_vehicle"]

_EPS = 1e-9
_LATENCY_RING = 1 << 16
_TRUTH_COLUMNS = 13


class VirtualVehicle(CommandsMixin, CommanderMixin, TelemetryMixin):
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
        self._timesync = TimesyncPeer()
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
            "timesync": self._timesync.status(),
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
        self._timesync.tick(self._links, self._clock() - self._t0)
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

    def _record_truth(self) -> None:
        if self._truth_n == self._truth.shape[0]:
            self._truth = np.concatenate([self._truth, np.empty_like(self._truth)])
        row = self._truth[self._truth_n]
        row[0] = self._t0 + self.sim.t
        row[1:11] = self.sim.world.state[0:10]
        row[11] = self.sim.fc.armed
        row[12] = int(self.sim.fc.mode)
        self._truth_n += 1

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
