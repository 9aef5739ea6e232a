"""``companion run``: the service on the vehicle.

Threads: one per link (FC over MAVLink, GNSS and magnetometer over serial) reads its
device and puts ``Chunk``s on one queue; Zenoh telemetry and the recorder have their own
writer threads; the control loop (the calling thread) does everything that decides:

    drain the queue in arrival order ─► record each chunk ─► its measurements into the estimator
    on an IMU sample, at the control rate: estimate ─► flight state machine ─► Pilot ─► FC

Only the control thread touches the estimator and the pilot, in the recorded order, so
``companion replay`` reproduces every estimate exactly. A tick is triggered by the IMU
sample that completes a control period (that sample's arrival → setpoint sent is the
latency reported); with no IMU the loop still ticks on a timer, so a silent FC is seen.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import logging
import math
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from estimator import Estimator, EstimatorConfig, ImuSample, NavState
from links import (
    Chunk, FcLink, FcLinkConfig, GnssDecoder, GnssDecoderConfig, MagDecoder, MagDecoderConfig,
    SerialConfig, SerialLink, Telemetry, TelemetryConfig, resolve_session_files,
)
from offboard import (
    GeometricConfig, HoverTrajectory, MpcConfig, MpcController, Pilot, PilotConfig, ThrustModel,
    VehicleParams,
)

from .config import CONFIG_DIR, ConfigError, apply_overrides, build, load_toml, merge, to_table
from .core import CompanionCore, Setpoint
from .flight import FLYING_PHASES, FailsafeConfig, MissionConfig, Phase
from .recording import Recorder, RecorderConfig
from .systemd import Notifier

log = logging.getLogger("companion")

SERVICE_FILES = ("vehicle.toml", "estimator.toml", "controller.toml", "companion.toml")
INTERRUPTED_MARKER = "flight-in-progress.json"


@dataclass(frozen=True)
class SerialDevice:
    """A serial sensor: where it is and how its bytes decode."""

    enabled: bool = True
    port: SerialConfig = field(default_factory=SerialConfig)


@dataclass(frozen=True)
class GnssDevice(SerialDevice):
    decoder: GnssDecoderConfig = field(default_factory=GnssDecoderConfig)


@dataclass(frozen=True)
class MagDevice(SerialDevice):
    decoder: MagDecoderConfig = field(default_factory=MagDecoderConfig)


@dataclass(frozen=True)
class LinksConfig:
    fc: FcLinkConfig = field(default_factory=FcLinkConfig)
    gnss: GnssDevice = field(default_factory=GnssDevice)
    mag: MagDevice = field(default_factory=MagDevice)


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = True
    # A directory gets one file per run, named by UTC start time and PID (a recording is
    # never overwritten, also not by a restart within the same second).
    path: str = "/var/lib/agile-companion/recordings"
    writer: RecorderConfig = field(default_factory=RecorderConfig)


@dataclass(frozen=True)
class ServiceConfig:
    vehicle_id: str = "agile1"
    control_rate_hz: float = field(default=100.0, metadata={"range": (10.0, 500.0), "unit": "Hz"})
    # Chunks waiting for the control thread; beyond this the newest are dropped and counted.
    queue_max: int = field(default=20000, metadata={"range": (100, 1000000)})
    # Stop once the flight is done (or failed safe and disarmed); False keeps serving.
    exit_when_done: bool = True
    # Longest the loop waits for data before ticking on its timer.
    idle_tick_s: float = field(default=0.02, metadata={"range": (0.001, 1.0), "unit": "s"})
    # Holds the in-flight marker: a flight that began and never ended (the process killed,
    # the board reset) leaves it behind, and no flight starts again until an operator
    # removes it (``companion run --clear-interrupted``).
    state_dir: str = "/var/lib/agile-companion"


@dataclass(frozen=True)
class ServiceSettings:
    """Everything ``companion run`` is built from, one TOML table per field."""

    service: ServiceConfig = field(default_factory=ServiceConfig)
    links: LinksConfig = field(default_factory=LinksConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    thrust: ThrustModel = field(default_factory=ThrustModel)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    pilot: PilotConfig = field(default_factory=PilotConfig)


def load_service_settings(extra: list[Path] = (), overrides: list[str] = ()) -> tuple[ServiceSettings, dict]:
    """Defaults from ``config/`` merged with ``extra`` files and ``a.b=VALUE`` overrides;
    also the merged table (the effective configuration, for status queries and recordings).
    The table is validated after each file is merged in, so an error names the file that made it invalid."""
    table: dict = {}
    for path in [CONFIG_DIR / name for name in SERVICE_FILES] + [Path(p) for p in extra]:
        t = load_toml(path)
        tel = t.get("telemetry")
        if isinstance(tel, dict) and isinstance(tel.get("session"), dict):
            # Certificate and key paths are relative to the file naming them, and may not leave it.
            try:
                tel["session"] = resolve_session_files(tel["session"], path.parent, "telemetry.session")
            except ValueError as e:
                raise ConfigError(f"{path}: {e}") from None
        # Merged first, then checked: an error names the file that made the table invalid.
        table = merge(table, t)
        build(ServiceSettings, table, str(path))
    table = apply_overrides(table, overrides)
    return settings_from_table(table), table


def settings_from_table(table: dict, source: str = "configuration") -> ServiceSettings:
    """Validated settings from a merged table (a config, or the one a recording carries)."""
    settings = build(ServiceSettings, table, source)
    # The links subtract each sensor's latency; the estimator's delay history is sized
    # from the same numbers, so there is one place to set them.
    links = settings.links
    est = dataclasses.replace(settings.estimator, gnss_latency_s=links.gnss.decoder.latency_s,
                              mag_latency_s=links.mag.decoder.latency_s,
                              attitude_latency_s=links.fc.decoder.attitude_latency_s)
    return dataclasses.replace(settings, estimator=est)


def make_decoders(settings: ServiceSettings) -> dict[str, Any]:
    """A fresh decoder per link name: what the links use live and replay uses again."""
    links = settings.links
    return {
        "fc": links.fc.make_decoder(),
        "gnss": GnssDecoder(links.gnss.decoder),
        "mag": MagDecoder(links.mag.decoder),
    }


def make_estimator(settings: ServiceSettings) -> Estimator:
    return Estimator(settings.estimator)


def make_core(settings: ServiceSettings, trajectory, *, solve_budget: bool = True) -> CompanionCore:
    """The service's companion core: a fresh estimator, the MPC (warmed up) with its
    geometric fallback, the flight director. ``solve_budget=False`` drops the pilot's
    wall-clock budget (replay: its solves take their own time)."""
    s = settings
    ctrl = MpcController(s.vehicle, s.mpc)
    pilot_config = dataclasses.replace(s.pilot, fallback=s.geometric)
    if not solve_budget:
        pilot_config = dataclasses.replace(pilot_config, solve_budget_ms=None)
    pilot = Pilot(ctrl, s.vehicle, s.thrust, make_estimator(s), pilot_config)
    _warm_up(ctrl)
    return CompanionCore(pilot, trajectory, s.mission, s.failsafe, s.links.fc.heartbeat_timeout_s)


def _recording_path(config: RecordingConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path(config.path) / f"flight-{stamp}-{os.getpid()}.mcap"


def _warm_up(controller, ticks: int = 5) -> None:
    """A few solves on a hover before anything flies: the first calls into the solver pay
    for allocations and caches (tens of ms) that must not land in a control tick."""
    hover = HoverTrajectory((0.0, 0.0, 1.0), 1.0)
    state = NavState(t=0.0, p=np.array([0.0, 0.0, 1.0]), v=np.zeros(3), q=np.array([1.0, 0.0, 0.0, 0.0]))
    for k in range(ticks):
        controller.update(0.01 * k, state, hover)
    controller.reset()


class LatencyStats:
    """Bounded reservoir of per-tick figures (ms): the last ``n`` values."""

    def __init__(self, n: int = 20000):
        self._v = np.zeros(n)
        self._n = 0

    def add(self, value_ms: float) -> None:
        self._v[self._n % self._v.size] = value_ms
        self._n += 1

    def summary(self, prefix: str) -> dict[str, float]:
        v = self._v[: min(self._n, self._v.size)]
        if v.size == 0:
            return {}
        return {f"{prefix}_median": float(np.median(v)), f"{prefix}_p99": float(np.percentile(v, 99)),
                f"{prefix}_max": float(v.max()), f"{prefix}_count": int(self._n)}


class Service:
    """The running service (module docstring). ``run()`` blocks until done or ``stop()``."""

    def __init__(self, settings: ServiceSettings, effective: dict, trajectory, *, clock: Callable[[], float] = time.monotonic,
                 recording_path: Path | None = None, notifier: Notifier | None = None):
        self.settings = settings
        self.effective = effective
        self.clock = clock
        self.notifier = notifier or Notifier()
        s = settings
        self.queue: queue.Queue[Chunk] = queue.Queue(maxsize=s.service.queue_max)
        self.core = make_core(s, trajectory)
        self.estimator, self.pilot, self.director = self.core.estimator, self.core.pilot, self.core.director
        self.trajectory = trajectory
        self.fc = FcLink(s.links.fc, self._sink, clock=clock)
        self.serial: dict[str, SerialLink] = {}
        decoders = make_decoders(s)
        for name in ("gnss", "mag"):
            dev = getattr(s.links, name)
            if dev.enabled:
                self.serial[name] = SerialLink(name, dev.port, decoders[name], self._sink, clock=clock)
        self.recorder: Recorder | None = None
        if s.recording.enabled or recording_path is not None:
            path = recording_path or _recording_path(s.recording)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.recorder = Recorder(path, {"config": effective, "trajectory": trajectory.name}, clock=clock,
                                     config=s.recording.writer)
            self.recording_path = path
        else:
            self.recording_path = None
        self.telemetry = Telemetry(s.telemetry, self.status, lambda: self.effective, clock=clock)
        self.counters = {"chunks": 0, "queue_dropped": 0, "ticks": 0, "timer_ticks": 0, "setpoints": 0,
                         "commands": 0, "tick_overruns": 0}
        self.latency = LatencyStats()
        self.solve = LatencyStats()
        self.solve_cpu = LatencyStats()
        self.tick_ms = LatencyStats()  # wall time of a whole tick (decide, send, record, publish)
        self.event_tick_ms: dict[str, float] = {}  # event kind -> wall time (ms) of the tick that decided it
        self.events: list[dict] = []
        self._dropping: dict[str, int] = {}  # link -> chunks dropped in its current run of drops
        self._stop = threading.Event()
        self._next_tick = -math.inf
        self.marker = Path(s.service.state_dir) / INTERRUPTED_MARKER
        if self.marker.exists():
            self.core.refuse(clock(), f"the flight recorded in {self.marker} never ended (service killed or "
                                          "board reset mid-flight?); inspect the vehicle, then run "
                                          "`companion run --clear-interrupted`")

    # -- link side (link threads) ------------------------------------------------------------
    def _sink(self, chunk: Chunk) -> None:
        try:
            self.queue.put_nowait(chunk)
        except queue.Full:
            # Decoded but never recorded: replay of this link diverges from here on, and
            # the recording says so, once per run of drops (an event per chunk under a
            # flood grew the recorder's never-dropping queue by ~35000 records a second).
            self.counters["queue_dropped"] += 1
            run = self._dropping.get(chunk.link, 0)
            self._dropping[chunk.link] = run + 1
            if run == 0 and self.recorder is not None:
                self.recorder.event(chunk.t, "queue_dropped", {"link": chunk.link})
        else:
            dropped = self._dropping.pop(chunk.link, 0)
            if dropped and self.recorder is not None:
                self.recorder.event(chunk.t, "queue_resumed", {"link": chunk.link, "dropped": dropped})

    # -- control side ------------------------------------------------------------------------
    def _ingest(self, chunk: Chunk) -> bool:
        """Record and apply one chunk; True if it carried an IMU sample."""
        self.counters["chunks"] += 1
        if self.recorder is not None:
            self.recorder.chunk(chunk)
        imu = False
        for m in chunk.measurements:
            self.core.ingest(m, chunk.t)
            imu = imu or isinstance(m, ImuSample)
        return imu

    def _drain(self, timeout: float) -> float | None:
        """Wait up to ``timeout`` for data, then ingest what is queued, in order, until the
        queue is empty or a tick is due after a whole control period of ingesting; the
        arrival time of the newest IMU sample ingested (None if none).

        Data arriving faster than it can be ingested (a flood) keeps the queue from ever
        emptying: draining it to the end stopped the control loop for as long as the flood
        lasted. Stopping as soon as a tick is due instead cut the catch-up after one slow
        tick (the reference table built at take-off: 140 ms for a 5-minute trajectory) to
        a single chunk, and the next tick saw the IMU as stale. What is left waits for the
        next drain; what no longer fits the queue is dropped and counted (``queue_dropped``)."""
        imu_arrival = None
        budget = 1.0 / self.settings.service.control_rate_hz
        try:
            chunk = self.queue.get(timeout=timeout)
            start = self.clock()
            while True:
                if self._ingest(chunk):
                    imu_arrival = chunk.t
                now = self.clock()
                if now >= self._next_tick and now - start >= budget:
                    break
                chunk = self.queue.get_nowait()
        except queue.Empty:
            pass
        return imu_arrival

    def tick(self, t: float, imu_arrival: float | None) -> None:
        """One control period at process time ``t``: the core decides, this carries it out."""
        self.counters["ticks"] += 1
        w0 = time.perf_counter()
        a = self.core.tick(t)
        state = a.estimate
        if state is not None and self.recorder is not None:
            self.recorder.estimate(t, state)
        if a.setpoint is not None:
            self._send(t, a.setpoint, imu_arrival)
        for name in a.commands:
            self.counters["commands"] += 1
            getattr(self.fc, name)()
        if a.event is not None:
            self._event(t, a.event.kind, a.event.detail)
            if a.phase == Phase.ARMING:
                self._mark_flight(t)
        self.notifier.watchdog(t)
        if state is not None:
            self.telemetry.publish("state", {"t": t, "p": state.p, "v": state.v, "q": state.q,
                                             "covariance_diag": np.diag(state.covariance), "phase": a.phase.value})
        tick_ms = (time.perf_counter() - w0) * 1e3
        self.tick_ms.add(tick_ms)
        self.counters["tick_overruns"] += tick_ms > 1e3 / self.settings.service.control_rate_hz
        if a.event is not None:  # the costly ticks, if any, are the ones that change phase
            self.event_tick_ms[a.event.kind] = tick_ms

    def _send(self, t: float, sp: Setpoint, imu_arrival: float | None) -> None:
        self.fc.send_rates(sp.body_rates, sp.thrust_normalized)
        sent = self.clock()
        self.counters["setpoints"] += 1
        cmd = sp.command
        if cmd is None:  # the idle stream before take-off
            return
        if imu_arrival is not None:
            self.latency.add((sent - imu_arrival) * 1e3)
        self.solve.add(cmd.solve_ms)
        cpu = getattr(self.pilot.controller, "cpu_ms", None)
        if cpu:
            # Against the wall time above: what the solve costs versus what preemption adds.
            self.solve_cpu.add(cpu[-1])
        if self.recorder is not None:
            self.recorder.setpoint(cmd)
        self.telemetry.publish("setpoint", {"t": t, "body_rates": cmd.body_rates, "thrust_normalized": cmd.thrust_normalized,
                                            "source": cmd.source, "solve_ms": cmd.solve_ms})

    def _event(self, t: float, kind: str, detail: dict) -> None:
        event = {"t": t, "kind": kind, **detail}
        self.events.append(event)
        log.info("%s %s", kind, detail)
        if self.recorder is not None:
            self.recorder.event(t, kind, detail)
        self.telemetry.publish("events", event)
        self.notifier.status(f"{self.director.phase.value}: {kind}")

    def health(self) -> dict:
        out = {"fc": self.fc.health(), "estimator": self.estimator.health()}
        out.update({name: link.health() for name, link in self.serial.items()})
        if self.recorder is not None:
            # Its queue never drops: "behind" (above the high-water mark) is how a writer
            # that cannot keep up shows before memory does.
            out["recorder"] = self.recorder.health()
        return out

    def status(self) -> dict:
        """What the status queryable and the exit summary report."""
        d = self.director
        out = {
            "phase": d.phase.value, "failsafe_reason": d.failsafe_reason, "trajectory": self.trajectory.name,
            "trajectory_t0": d.trajectory_t0,
            "counters": {**self.counters, "estimator_rejected": self.core.counters["estimator_rejected"]},
            "pilot": dict(self.pilot.counters),
            "events": list(self.events), "recording": str(self.recording_path) if self.recording_path else None,
            "links": {"fc": self.fc.health(), **{name: link.health() for name, link in self.serial.items()}},
            "telemetry": self.telemetry.health(),
            "recorder": self.recorder.health() if self.recorder is not None else None,
        }
        out.update(self.latency.summary("latency_ms"))
        out.update(self.solve.summary("mpc_solve_ms"))
        out.update(self.solve_cpu.summary("mpc_cpu_solve_ms"))
        out.update(self.tick_ms.summary("tick_ms"))
        out["event_tick_ms"] = dict(self.event_tick_ms)
        return out

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> dict:
        """Start the links, serve until done or stopped, shut everything down; the status."""
        period = 1.0 / self.settings.service.control_rate_hz
        self.telemetry.start()
        self.fc.start()
        for link in self.serial.values():
            link.start()
        # Everything built so far (solver, tables, modules) lives as long as the process: take
        # it out of the collector's generations, so a full collection cannot stall a tick.
        gc.collect()
        gc.freeze()
        self.notifier.ready()
        self._event(self.clock(), "started", {"recording": str(self.recording_path) if self.recording_path else None})
        next_health = 0.0
        try:
            while not self._stop.is_set():
                imu_arrival = self._drain(self.settings.service.idle_tick_s)
                now = self.clock()
                if imu_arrival is not None and now >= self._next_tick:
                    # On schedule, or restart the schedule after a stall instead of
                    # bursting ticks to catch up.
                    self._next_tick = self._next_tick + period if now - self._next_tick < period else now + period
                    self.tick(now, imu_arrival)
                elif now >= self._next_tick + 2 * period:
                    # No IMU for two periods: tick anyway so the state machine sees it.
                    self._next_tick = now + period
                    self.counters["timer_ticks"] += 1
                    self.tick(now, None)
                if now >= next_health:
                    next_health = now + 0.5
                    health = self.health()
                    self.telemetry.publish("health", health)
                    self.telemetry.publish("estimator", health["estimator"])
                    self.telemetry.publish("timing", {**self.latency.summary("latency_ms"), **self.solve.summary("mpc_solve_ms")})
                if self.settings.service.exit_when_done and self._finished():
                    break
        finally:
            self._shutdown()
        return self.status()

    def _mark_flight(self, t: float) -> None:
        """Leave the in-flight marker (see ``ServiceConfig.state_dir``)."""
        try:
            self.marker.parent.mkdir(parents=True, exist_ok=True)
            self.marker.write_text(json.dumps({"pid": os.getpid(), "t": t, "trajectory": self.trajectory.name,
                                               "recording": str(self.recording_path)}))
        except OSError as e:
            log.error("cannot write the in-flight marker %s: %s", self.marker, e)

    def _finished(self) -> bool:
        d, st = self.director, self.core.fc_status
        return d.phase == Phase.DONE or (d.phase == Phase.FAILSAFE and st is not None and not st.armed)

    def _shutdown(self) -> None:
        self.notifier.stopping()
        if self.director.phase in FLYING_PHASES:
            # Stopped mid-flight (signal): hand the vehicle to the FC rather than let the
            # offboard-loss timeout decide. The marker stays: the flight did not end.
            self.fc.hold()
        elif self._finished() and self.director.flight is not None:
            self.marker.unlink(missing_ok=True)
        self.fc.stop()
        for link in self.serial.values():
            link.stop()
        if self.recorder is not None:
            self.recorder.event(self.clock(), "stopped", {"phase": self.director.phase.value})
            self.recorder.close()
        self.telemetry.stop()
        self.notifier.close()


def clear_interrupted(settings: ServiceSettings) -> Path | None:
    """Remove the in-flight marker left by a flight that never ended; its path, if any."""
    marker = Path(settings.service.state_dir) / INTERRUPTED_MARKER
    if marker.exists():
        marker.unlink()
        return marker
    return None


def run_service(settings: ServiceSettings, effective: dict, trajectory, recording_path: Path | None = None) -> dict:
    """Build and run the service; SIGINT/SIGTERM stop it cleanly (the exit summary's
    ``stopped_by`` names the signal, None when the flight ended by itself)."""
    service = Service(settings, effective, trajectory, recording_path=recording_path)
    stopped_by: list[str] = []

    def stop(signum, _frame) -> None:
        stopped_by.append(signal.Signals(signum).name)
        service.stop()

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        status = service.run()
        status["stopped_by"] = stopped_by[0] if stopped_by else None
        return status
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def check_config(settings: ServiceSettings) -> dict:
    """The effective configuration as a plain table (``--check-config``)."""
    return to_table(settings)
