"""Resource bounds (issue 6): everything that grows per tick or per message is bounded, and a
flood — 10× the configured IMU and GNSS rates — grows neither memory nor the cost per sample,
nor stops the control loop.

What grows per tick or per message, and what bounds it (one check each below):

| structure | bound |
|---|---|
| ``MpcController.solve_ms`` / ``cpu_ms`` / ``iterations`` | ``timing_window`` .. 2 × ``timing_window`` |
| ``Service.queue`` | ``queue_max``; the overflow counted, one recorder event per run of drops |
| ``Service`` drain | a whole control period of ingesting, then the due tick |
| ``Service.events`` | the flight state machine: each phase is entered at most once |
| ``LatencyStats`` reservoirs | fixed size |
| ``Pilot.counters`` | fixed keys |
| estimator history | ``history_horizon_s`` of nodes (at most ``history_capacity``), their measurements with them |
| ``ErrorStateEKF`` per-dt cache | ``DT_CACHE_SIZE`` entries (the oldest dropped) |
| ``Aligner`` IMU window | ``window_s`` |
| ``Aligner`` magnetometer samples | **not bounded** while at rest without a fix (xfail below) |
| ``FcDecoder`` buffer | one frame (≤ 280 bytes) |
| ``FcClock`` window | ``window_s`` of arrivals |
| ``SigningVerifier`` streams | ``max_streams`` |
| ``NmeaFramer`` buffer | ``max_length`` + 3 |
| ``GnssDecoder`` | one epoch's sentences, its clock window |
| ``SerialLink`` | one read of ``read_size`` bytes |
| ``Telemetry`` queue | ``queue_size``, oldest dropped; with no session (ground gone) all dropped |
| ``Recorder`` queue | unbounded by design (it never drops): depth and high-water state in the service's health |

Not bounded, by design: the virtual vehicle's truth log (13 float64 per row at
``truth_rate_hz``, 37 MB an hour at 100 Hz: the simulator's record for scoring) and the
lockstep ``FlightLog`` (preallocated for the whole run). ``tools/soak.py`` runs the long
soaks (30 simulated minutes lockstep, 5 minutes loopback).

The flood tests measure memory with tracemalloc (and the service process's RSS) and check
that the control loop keeps ticking; their thresholds are generous (a 2-core machine shared
with other work), the numbers are what ``tools/soak.py`` reports.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import math
import socket
import threading
import time
import tomllib
import tracemalloc

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.flight import FailsafeConfig, FlightDirector, MissionConfig, Observation, Phase
from companion.loopback import Loopback, LoopbackRun, load_estimates
from companion.recording import EventRecord, read_recording
from companion.service import LatencyStats, Service, load_service_settings
from estimator import Estimator, EstimatorConfig, FixQuality, GnssFix, ImuSample, MagSample, NavState
from estimator import ekf as ekf_module
from estimator.ekf import DT_CACHE_SIZE
from links import (
    Chunk, FcClock, FcDecoder, FcLinkConfig, GnssDecoder, GnssDecoderConfig, NmeaFramer, SerialConfig, SerialLink,
    SessionConfig, SigningVerifier, Telemetry, TelemetryConfig, advance_signing, enable_signing, encode_gnss_epoch,
    encode_mag_line, load_signing_key, px4_custom_mode, signing_timestamp,
)
from offboard import HoverTrajectory, MpcConfig, MpcController, Pilot, ThrustModel, VehicleParams
from sitl.sensors import GnssConfig
from sitl.virtual_pty import PtyDevice

IMU_FLOOD_HZ = 10 * FcLinkConfig().imu_rate_hz  # 4000 Hz
GNSS_FLOOD_HZ = 10 * GnssConfig().rate_hz  # 50 Hz
GRAVITY_FRD = (0.0, 0.0, -9.81)  # at rest the accelerometer reads +g up, -z in FRD
UTC0 = 1.7e9  # a UNIX time for the simulated receiver's epochs
ORIGIN = GnssConfig()  # the simulator's local origin (lat, lon, height)


def _rest_state(t: float) -> tuple[NavState, ImuSample]:
    """At rest at the origin, level, facing east, with a converged covariance."""
    cov = np.diag([1e-4] * 3 + [1e-4] * 3 + [1e-4] * 3 + [1e-6] * 3 + [1e-4] * 3)
    state = NavState(t=t, p=np.zeros(3), v=np.zeros(3), q=np.array([1.0, 0.0, 0.0, 0.0]), covariance=cov,
                     gyro_bias=np.zeros(3), accel_bias=np.zeros(3))
    return state, ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81]))


def _lla() -> np.ndarray:
    return np.array([math.radians(ORIGIN.origin_lat_deg), math.radians(ORIGIN.origin_lon_deg), ORIGIN.origin_height])


def _epoch(k: int) -> bytes:
    """GNSS epoch ``k`` at the flood rate: RTK fixed at the origin, at rest."""
    return encode_gnss_epoch(UTC0 + k / GNSS_FLOOD_HZ, _lla(), int(FixQuality.RTK_FIXED), 20,
                             np.array([0.01, 0.01, 0.02]), np.zeros(2))


class _FcEncoder:
    """MAVLink 2 frames as the FC (system 1, autopilot component 1) sends them; signed with
    ``key`` when given (timestamps from the wall clock, as a signing FC's)."""

    def __init__(self, key: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.signed = key is not None
        if self.signed:
            enable_signing(self.mav, key, 0)

    def _pack(self, msg) -> bytes:
        if self.signed:
            advance_signing(self.mav, signing_timestamp(time.time()))
        return msg.pack(self.mav)

    def imu(self, time_usec: int, rng: np.random.Generator) -> bytes:
        g = rng.normal(0.0, 0.005, 3)
        a = np.add(GRAVITY_FRD, rng.normal(0.0, 0.02, 3))
        return self._pack(mavlink.MAVLink_highres_imu_message(time_usec, *a, *g, 0.2, 0.0, 0.4, 1013.0, 0.0, 100.0,
                                                              25.0, 0b111111, 0))

    def heartbeat(self) -> bytes:
        return self._pack(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            px4_custom_mode(3), mavlink.MAV_STATE_STANDBY, 3))


# --- per-tick and per-message structures ----------------------------------------------------

def test_mpc_timing_lists_stay_within_their_window():
    mpc = MpcController(VehicleParams(), MpcConfig(timing_window=10))
    hover = HoverTrajectory((0.0, 0.0, 1.0), 10.0)
    state = NavState(t=0.0, p=np.array([0.0, 0.0, 1.0]), v=np.zeros(3), q=np.array([1.0, 0.0, 0.0, 0.0]))
    for k in range(65):
        mpc.update(0.01 * k, state, hover)
        for samples in (mpc.solve_ms, mpc.cpu_ms, mpc.iterations):
            assert min(k + 1, 10) <= len(samples) <= 20
        assert mpc.last_solve_ms == mpc.solve_ms[-1]
    # The default keeps 100 s at 100 Hz at least, what the benchmark and a status need.
    assert MpcConfig().timing_window == 10000


def test_latency_reservoir_and_pilot_counters_are_fixed_size():
    stats = LatencyStats(n=100)
    for k in range(10_000):
        stats.add(float(k % 7))
    assert stats._v.size == 100 and stats.summary("x")["x_count"] == 10_000
    mpc = MpcController(VehicleParams(), MpcConfig(timing_window=10))
    pilot = Pilot(mpc, VehicleParams(), ThrustModel())
    keys = set(pilot.counters)
    hover = HoverTrajectory((0.0, 0.0, 1.0), 10.0)
    state = NavState(t=0.0, p=np.array([0.0, 0.0, 1.0]), v=np.zeros(3), q=np.array([1.0, 0.0, 0.0, 0.0]))
    for k in range(40):
        if k % 3 == 0:
            mpc.fail_next()  # fallback ticks are counted, under the same keys
        pilot.command(0.01 * k, 0.01 * k, state, hover)
    assert set(pilot.counters) == keys and pilot.counters["solver_failure"] > 0


def test_flight_events_are_bounded_by_the_state_machine():
    """Each phase is entered once at most, so ``Service.events`` (one per decision with an
    event) cannot grow with the length of a run: a whole flight, then 15 minutes of random
    observations (links coming and going, arming, leaving offboard)."""
    rng = np.random.default_rng(1)
    director = FlightDirector(HoverTrajectory((0.0, 0.0, 1.0), 3.0), MissionConfig(start="auto"), FailsafeConfig())
    state = NavState(t=0.0, p=np.zeros(3), v=np.zeros(3), q=np.array([1.0, 0.0, 0.0, 0.0]),
                     covariance=np.eye(15) * 1e-6)
    kinds = []
    for k in range(90_000):
        t = 0.01 * k
        if director.phase in (Phase.DONE, Phase.FAILSAFE):
            armed, connected = bool(rng.random() < 0.5), bool(rng.random() < 0.9)
        else:  # an FC that does what it is asked: armed and in offboard once asked, disarmed after landing
            connected = True
            armed = director.phase not in (Phase.WAITING, Phase.ALIGNING, Phase.READY, Phase.LANDING)
        o = Observation(t=t, fc_connected=connected, fc_armed=armed, fc_offboard=armed, last_imu_t=t,
                        last_gnss_t=t, gnss_fix=int(FixQuality.RTK_FIXED), mag_seen=True,
                        state=dataclasses.replace(state, t=t), consecutive_fallbacks=0)
        d = director.step(o)
        if d.event is not None:
            kinds.append(d.event[0])
    assert kinds[-1] == "done" and len(kinds) <= len(Phase), kinds


def test_estimator_history_and_ekf_caches_are_bounded():
    """Jittery timestamps (as mapped FC times are) and a state_at at every tick at an odd
    time: the history stays within its time span, the per-dt cache at its bound."""
    est = Estimator(EstimatorConfig(gnss_latency_s=0.2))
    state, imu = _rest_state(0.0)
    est.initialize(state, imu)
    rng = np.random.default_rng(2)
    f = est._filter
    t = 0.0
    for k in range(1, 4001):
        t += 0.0025 + rng.uniform(-2e-5, 2e-5)
        est.add_imu(ImuSample(t, rng.normal(0.0, 0.005, 3), np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.02, 3)))
        if k % 40 == 0:  # 10 Hz GNSS, 0.2 s late: fused into the past and re-propagated
            est.add_gnss(GnssFix(t - 0.2, np.zeros(3), np.full(3, 0.01), FixQuality.RTK_FIXED))
        if k % 4 == 0:
            est.state_at(t + rng.uniform(0.0, 0.002))
        assert len(f.nodes) == len(f._times) <= est.config.history_capacity
        assert len(f.nodes) < 3 or f._times[-1] - f._times[1] < est.config.history_horizon_s
    assert sum(len(n.records) for n in f.nodes) <= len(f.nodes)
    assert len(f.core._dt_cache) <= DT_CACHE_SIZE
    gnss = est.health()["gnss"]  # the first fixes are older than the history and dropped
    assert gnss["accepted"] + gnss["rejected"] + gnss["dropped"] == 100 and gnss["accepted"] >= 95


def test_aligner_imu_window_is_bounded():
    est = Estimator(EstimatorConfig())
    rng = np.random.default_rng(3)
    rate = 400.0
    for k in range(4000):  # 10 s at rest and no fix: never aligns
        est.add_imu(ImuSample(k / rate, rng.normal(0.0, 0.005, 3), np.array([0.0, 0.0, 9.81])))
    window = est.config.alignment.window_s
    assert not est.aligned and len(est._aligner._t) <= window * rate + 2


@pytest.mark.xfail(strict=True, reason="estimator/alignment.py keeps every magnetometer sample taken at rest "
                                       "until a fix arrives: a vehicle waiting on the ground for RTK grows by "
                                       "~20 kB per second of 100 Hz magnetometer (see the report of issue 6)")
def test_aligner_magnetometer_samples_are_bounded():
    """At rest, no fix yet (RTK still converging): what the aligner holds must stop growing."""
    est = Estimator(EstimatorConfig())
    rng = np.random.default_rng(4)
    held = []
    for k in range(6000):  # 60 s at rest, IMU and magnetometer at 100 Hz
        t = k / 100.0
        est.add_imu(ImuSample(t, rng.normal(0.0, 0.005, 3), np.array([0.0, 0.0, 9.81])))
        est.add_mag(MagSample(t, np.array([0.0, 0.45, -0.89])))
        if k in (2999, 5999):
            held.append(len(est._aligner._mag))
    assert not est.aligned and held[1] <= held[0] + 10, held


def test_fc_decoder_buffer_and_clock_window_are_bounded():
    rng = np.random.default_rng(5)
    dec = FcDecoder()
    enc = _FcEncoder()
    longest = 0
    stream = [enc.heartbeat()] + [enc.imu(1_000_000 + 250 * k, rng) for k in range(8000)]
    garbage = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
    t = 100.0
    for k, frame in enumerate(stream):
        t += 0.00025
        # Frames cut anywhere, garbage between them (a noisy serial FC link).
        cut = int(rng.integers(0, len(frame)))
        dec.decode(t, frame[:cut])
        longest = max(longest, dec.buffered)
        dec.decode(t + rng.uniform(0.0, 1e-3), frame[cut:] + garbage[k * 20:k * 20 + int(rng.integers(0, 20))])
        longest = max(longest, dec.buffered)
    assert longest <= 280  # the longest MAVLink 2 frame, signed
    assert dec.message_counts["HIGHRES_IMU"] > 7000 and len(dec.message_counts) <= len(mavlink.mavlink_map)
    # 2 s of arrivals at most, whatever the jitter (here 4 kHz with up to 1 ms of delay).
    assert len(dec.clock._window) <= dec.clock.config.window_s * IMU_FLOOD_HZ * 2
    clock = FcClock()
    for k in range(20_000):  # offsets rising all the time: nothing leaves the deque but by age
        clock.update(k * 0.00025, k * 0.00025 * 0.999)
    assert len(clock._window) <= clock.config.window_s / 0.00025 + 1


def test_signing_streams_are_capped():
    key = bytes(range(32))
    verifier = SigningVerifier(key, max_streams=64)
    refused = 0
    for system in range(1, 101):
        mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=1)
        enable_signing(mav, key, 0)
        frame = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav)
        refused += verifier.check(frame) == "too_many_streams"
    assert refused == 36 and len(verifier._streams) == 64


def test_nmea_framer_and_gnss_decoder_are_bounded():
    framer = NmeaFramer(max_length=1024)
    worst = 0
    for chunk in (b"$" + b"A" * 5000, b"$GNGGA," + b"1" * 3000, b"x" * 100_000, b"$" * 10_000):
        for i in range(0, len(chunk), 97):
            framer.feed(chunk[i:i + 97])
            worst = max(worst, framer.buffered)
    assert worst <= 1024 + 3
    dec = GnssDecoder(GnssDecoderConfig(origin_lat_deg=ORIGIN.origin_lat_deg, origin_lon_deg=ORIGIN.origin_lon_deg,
                                        origin_height_m=ORIGIN.origin_height))
    fixes = 0
    for k in range(int(20 * GNSS_FLOOD_HZ)):  # 20 s at 50 Hz
        fixes += len(dec.decode(10.0 + k / GNSS_FLOOD_HZ + 0.005, _epoch(k)))
        assert len(dec._epoch.sentences) <= 4 and len(dec._seen) <= 4 and dec.framer.buffered <= 1027
    assert fixes >= 20 * GNSS_FLOOD_HZ - 1
    assert len(dec.clock._window) <= dec.clock.config.window_s * GNSS_FLOOD_HZ + 1


def test_serial_link_delivers_reads_of_bounded_size():
    chunks: list[Chunk] = []
    # loop:// takes the time the bytes would need at the baud rate: 1 kB writes at 12 MBd.
    config = SerialConfig(url="loop://", baudrate=12_000_000, read_size=512, read_timeout_s=0.05, write_timeout_s=1.0)
    link = SerialLink("gnss", config, GnssDecoder(), chunks.append)
    link.start()
    try:
        assert _wait(lambda: link.connected, 2.0)
        payload = b"".join(_epoch(k) for k in range(400))
        assert all(link.write(payload[i:i + 1024]) for i in range(0, len(payload), 1024))
        assert _wait(lambda: sum(len(c.data) for c in chunks) == len(payload), 5.0)
    finally:
        link.stop()
    assert max(len(c.data) for c in chunks) <= 512


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_telemetry_with_the_ground_gone_stays_bounded(mode):
    """The ground station's end is down: as a client the session cannot open and what is
    queued is dropped; as a peer it opens and puts to nobody. Either way the queue stays at
    its size, every payload is accounted for and the Python heap stays flat."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]  # nothing listens here once the socket is closed
    session = SessionConfig(mode=mode, listen=[], connect=[f"tcp/127.0.0.1:{closed}"], multicast_scouting=False)
    telemetry = Telemetry(TelemetryConfig(vehicle_id="bounds", session=session, queue_size=64, reopen_s=0.2),
                          dict, dict)
    payload = {"t": 0.0, "p": np.zeros(3)}
    sent = 0
    telemetry.start()
    tracemalloc.start()
    try:
        before = None
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            for _ in range(100):
                telemetry.publish("events", payload)
                sent += 1
            assert telemetry.health()["queued"] <= 64
            if before is None and sent >= 2000:
                before = tracemalloc.get_traced_memory()[0]
            time.sleep(0.005)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
        telemetry.stop()
    h = telemetry.health()
    assert h["published"] + h["dropped"] + h["queued"] + h["errors"] == sent
    assert (h["published"] == 0) if mode == "client" else (h["published"] > 0)
    assert grown < 256 * 1024, grown


# --- the service's queue and drain ----------------------------------------------------------

def _service_settings(tmp_path, *extra: str):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return load_service_settings(overrides=[
        f'links.fc.connection="udpin://127.0.0.1:{port}"', "links.gnss.enabled=false", "links.mag.enabled=false",
        "telemetry.session.listen=[]", f'service.state_dir="{tmp_path}"', "service.exit_when_done=false", *extra])


def _imu_chunk(t: float) -> Chunk:
    return Chunk("fc", time.monotonic(), b"\xfd", (ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81])),))


def test_service_queue_overflow_is_counted_and_recorded_once_per_run(tmp_path):
    settings, table = _service_settings(tmp_path, "service.queue_max=100")
    service = Service(settings, table, HoverTrajectory((0.0, 0.0, 1.0), 5.0), recording_path=tmp_path / "r.mcap")
    for k in range(1000):
        service._sink(_imu_chunk(k * 0.0025))
    assert service.queue.qsize() == 100 and service.counters["queue_dropped"] == 900
    service._drain(0.0)
    service._sink(_imu_chunk(2.5))
    service.recorder.close()
    events = [r for r in read_recording(tmp_path / "r.mcap") if isinstance(r, EventRecord)]
    assert [(e.kind, e.detail) for e in events] == [("queue_dropped", {"link": "fc"}),
                                                    ("queue_resumed", {"link": "fc", "dropped": 900})]
    assert service.status()["recorder"]["state"] == "closed" and "recorder" in service.health()


class _SlowIngest(Service):
    """Ingestion slower than the flood, whatever the estimator's speed."""

    INGEST_S = 0.0005

    def _ingest(self, chunk: Chunk) -> bool:
        time.sleep(self.INGEST_S)
        return super()._ingest(chunk)


def test_service_keeps_ticking_when_ingestion_cannot_keep_up(tmp_path):
    """10× IMU (4000 chunks/s) into a service that ingests 2000/s at most: the queue stays
    full, the overflow is dropped and counted, the recorder's queue and the Python heap stay
    flat, and the loop still ticks (it stopped altogether when the drain ran to the end)."""
    settings, table = _service_settings(tmp_path, "service.queue_max=1000")
    service = _SlowIngest(settings, table, HoverTrajectory((0.0, 0.0, 1.0), 5.0), recording_path=tmp_path / "r.mcap")
    stop = threading.Event()
    sent = [0]

    def flood():
        t0 = time.monotonic()
        while not stop.is_set():
            due = int((time.monotonic() - t0) * IMU_FLOOD_HZ)
            while sent[0] < due:
                service._sink(_imu_chunk(sent[0] / IMU_FLOOD_HZ))
                sent[0] += 1
            time.sleep(0.001)

    runner = threading.Thread(target=service.run, daemon=True)
    producer = threading.Thread(target=flood, daemon=True)
    tracemalloc.start()
    try:
        runner.start()
        producer.start()
        time.sleep(1.0)  # the queue fills
        ticks0, traced0 = service.counters["ticks"], tracemalloc.get_traced_memory()[0]
        recorder_depth = []
        for _ in range(20):
            time.sleep(0.1)
            recorder_depth.append(service.recorder.health()["queue_depth"])
        ticks = service.counters["ticks"] - ticks0
        grown = tracemalloc.get_traced_memory()[0] - traced0
    finally:
        tracemalloc.stop()
        stop.set()
        producer.join(2.0)
        service.stop()
        runner.join(10.0)
        gc.unfreeze()  # run() froze the heap of this test process
    c = service.counters
    assert c["queue_dropped"] > 0 and c["chunks"] + c["queue_dropped"] + service.queue.qsize() == sent[0]
    # 200 periods in 2 s; half of them is plenty of margin on a loaded machine, 0 the old drain.
    assert ticks >= 100, ticks
    assert max(recorder_depth) < 2000, recorder_depth
    assert grown < 2 * 2**20, grown


# --- floods: decoders and estimator, in process ----------------------------------------------

def test_decoder_and_estimator_flood_is_flat_in_memory_and_cost():
    """4 s of stream at 10× the IMU rate (HIGHRES_IMU at 4 kHz, one datagram each) and 10×
    the GNSS rate (50 Hz NMEA epochs) through the real decoders into an aligned estimator:
    the traced heap after the first second does not grow, and neither does the CPU time per
    second of stream."""
    rng = np.random.default_rng(6)
    enc = _FcEncoder()
    fc = FcDecoder()
    gnss = GnssDecoder(GnssDecoderConfig(origin_lat_deg=ORIGIN.origin_lat_deg, origin_lon_deg=ORIGIN.origin_lon_deg,
                                         origin_height_m=ORIGIN.origin_height))
    est = Estimator(EstimatorConfig())
    fc.decode(0.0, enc.heartbeat())
    seconds, per_epoch = 4, int(IMU_FLOOD_HZ / GNSS_FLOOD_HZ)
    frames = [enc.imu(1_000_000 + int(k * 1e6 / IMU_FLOOD_HZ), rng) for k in range(int(seconds * IMU_FLOOD_HZ))]
    cpu = []
    fixes = 0
    first = None
    tracemalloc.start()
    try:
        for second in range(seconds):
            c0 = time.thread_time()
            for k in range(int(second * IMU_FLOOD_HZ), int((second + 1) * IMU_FLOOD_HZ)):
                arrival = 10.0 + k / IMU_FLOOD_HZ + 2e-4
                for m in fc.decode(arrival, frames[k]):
                    if not est.aligned:
                        state, imu = _rest_state(m.t)
                        est.initialize(state, imu)
                    est.add(m)
                if k % per_epoch == 0:
                    for fix in gnss.decode(arrival, _epoch(k // per_epoch)):
                        fixes += 1
                        est.add(fix)
                if k % 40 == 0:
                    est.state_at(arrival)  # the control loop's query, at 100 Hz
            cpu.append(time.thread_time() - c0)
            if second == 0:
                first = tracemalloc.take_snapshot()
        last = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    health = est.health()
    assert health["imu_samples"] == len(frames) and fixes >= seconds * GNSS_FLOOD_HZ - 1
    assert health["gnss"]["accepted"] >= fixes - 5
    span = est._filter._times[-1] - est._filter._times[1]
    assert health["history_nodes"] <= est.config.history_capacity and span < est.config.history_horizon_s
    # Flat: what the first second set up (the history, decoder state) is all there is. The
    # EKF's per-dt cache is left out: every state_at between IMU samples is a new dt, so
    # it fills to its bound, checked instead.
    core = est._filter.core
    assert len(core._dt_cache) <= DT_CACHE_SIZE
    ekf = tracemalloc.Filter(False, ekf_module.__file__)
    grown = sum(d.size_diff for d in last.filter_traces([ekf]).compare_to(first.filter_traces([ekf]), "filename"))
    assert grown < 256 * 1024, grown
    assert max(cpu[2:]) < 2.0 * min(cpu[1:]), cpu


# --- flood: the service process on its real links ---------------------------------------------

class _FloodingFc:
    """An FC and its sensors at 10× their rates, for a service process: HIGHRES_IMU at
    4 kHz over UDP (one datagram each, as PX4 sends them), HEARTBEAT at 1 Hz (disarmed, in
    position mode), NMEA epochs at 50 Hz and magnetometer lines at 10 Hz on ptys; the
    vehicle at rest at the origin, level, facing east. MAVLink signed with ``key`` when
    given. Counts the setpoints the service sends back and when they arrive."""

    MAG_HZ = 10.0

    def __init__(self, port: int, gnss_path, mag_path, key: bytes | None = None) -> None:
        self.key = key
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.peer = ("127.0.0.1", port)
        self.gnss, self.mag = PtyDevice("gnss", gnss_path), PtyDevice("mag", mag_path)
        self.gnss.plug()
        self.mag.plug()
        self.sent = {"imu": 0, "gnss": 0, "mag": 0, "heartbeat": 0}
        self.setpoint_times: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sock.close()
        self.gnss.close()
        self.mag.close()

    def _send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            pass  # the service is not listening yet

    def _run(self) -> None:
        enc, rng = _FcEncoder(self.key), np.random.default_rng(7)
        t0 = time.monotonic()
        rates = {"imu": IMU_FLOOD_HZ, "gnss": GNSS_FLOOD_HZ, "mag": self.MAG_HZ, "heartbeat": 1.0}
        while not self._stop.is_set():
            elapsed = time.monotonic() - t0
            for kind, rate in rates.items():
                while self.sent[kind] <= elapsed * rate:
                    k = self.sent[kind]
                    if kind == "imu":
                        self._send(enc.imu(5_000_000 + int(k * 1e6 / rate), rng))
                    elif kind == "heartbeat":
                        self._send(enc.heartbeat())
                    elif kind == "gnss":
                        self.gnss.write(_epoch(k))
                    else:  # north and down at 63° inclination, body = world (facing east)
                        self.mag.write(encode_mag_line(np.array([0.0, 0.454, -0.891]), k))
                    self.sent[kind] += 1
            self._receive()
            self.gnss.drain()
            self.mag.drain()
            time.sleep(0.0005)

    def _receive(self) -> None:
        while True:
            try:
                data = self.sock.recv(2048)
            except BlockingIOError:
                return
            now = time.monotonic()
            # MAVLink 2 message id in bytes 7..9 of each frame; one frame per datagram here.
            if len(data) > 10 and data[0] == mavlink.PROTOCOL_MARKER_V2 and \
                    int.from_bytes(data[7:10], "little") == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
                self.setpoint_times.append(now)


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _wait(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


FLOOD_S = 20.0


@pytest.mark.slow
def test_service_process_under_a_10x_flood_stays_responsive_and_flat(tmp_path):
    """The service as on the vehicle (``companion run``, its real links — the FC link signed
    as the loopback configures it — and its recording) fed 10× the IMU and GNSS rates: it aligns, reaches ready and streams its idle setpoints at
    the control rate (measured where the FC receives them), its RSS stays flat once the
    flood is steady, and every chunk the links delivered is either ingested or counted as
    dropped."""
    run = LoopbackRun(tmp_path)
    loop = Loopback("hover", 1, run, service_overrides={
        "mission": {"start": "rc", "ready_heading_sigma_deg": 30.0},
        "links.mag.decoder": {"axes": ["x", "y", "z"]},
    })
    vehicle = tomllib.loads(run.vehicle_config.read_text())["virtual"]
    key = vehicle.get("signing_key_file")  # the FC link is signed as the loopback configures it
    fc = _FloodingFc(vehicle["companion"]["remote_port"], run.directory / "gnss", run.directory / "mag",
                     load_signing_key(key) if key else None)
    rss: list[tuple[float, float]] = []
    fc.start()
    try:
        service = loop.start_service()
        t0 = time.monotonic()
        while time.monotonic() - t0 < FLOOD_S and service.poll() is None:
            value = _rss_mb(service.pid)
            if value is not None:
                rss.append((time.monotonic() - t0, value))
            time.sleep(0.25)
        assert service.poll() is None, (tmp_path / "service.log").read_text()[-3000:]
    finally:
        loop.stop()
        fc.stop()
    status = json.loads(run.summary.read_text())
    assert status["phase"] == "ready", (status["phase"], status["failsafe_reason"])
    # Setpoints at the FC over the last 8 s: the control rate, without a gap the FC's
    # offboard-loss timeout would notice.
    recent = np.array([t for t in fc.setpoint_times if t >= fc.setpoint_times[-1] - 8.0])
    gaps = np.diff(recent)
    assert len(recent) >= 0.8 * 8.0 * 100.0 and np.median(gaps) < 0.012 and gaps.max() < 0.25, \
        (len(recent), float(np.median(gaps)), float(gaps.max()))
    # The estimator ran on the flood: every estimate recorded, at the tick times.
    ticks = np.array([e.t for e in load_estimates(run.recording)])
    assert len(ticks) > 500 and np.median(np.diff(ticks)) < 0.012
    # Memory: flat over the last half of the run (the queue and recorder bounded).
    late = [v for t, v in rss if t >= FLOOD_S / 2]
    assert max(late) - late[0] < 10.0, rss
    # Accounting: each delivered chunk ingested, dropped and counted, or still queued at the stop.
    links = status["links"]
    delivered = sum(links[name]["counters"]["chunks"] for name in ("fc", "gnss", "mag"))
    handled = status["counters"]["chunks"] + status["counters"]["queue_dropped"]
    queue_max = 20000
    assert delivered - queue_max <= handled <= delivered
    assert status["recorder"]["state"] in ("ok", "closed") and status["recorder"]["encode_errors"] == 0
    assert fc.sent["imu"] >= 0.9 * FLOOD_S * IMU_FLOOD_HZ
