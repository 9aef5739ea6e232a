"""Recording and replay (companion.recording): a recorded estimator run replays bit-for-bit
through fresh decoders and a fresh estimator; truncated and killed recordings stay readable;
floats, metadata and counters round-trip; the recording calls are cheap and never lossy.

The links' real decoders are written elsewhere; replay is generic over decoders, so these
tests use a small framed binary codec of their own (stateful across chunk boundaries and
stamping from the arrival time, like the real ones).
"""
from __future__ import annotations

import json
import math
import os
import select
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk as McapChunk
from mcap.records import Message
from mcap.stream_reader import breakup_chunk

from companion.config import build, to_table
from companion.recording import (
    EstimateRecord, EventRecord, RawRecord, Recorder, RecorderConfig, SetpointRecord, inspect_recording,
    read_recording, recording_metadata,
)
from companion.core import CompanionCore
from companion.flight import FailsafeConfig, MissionConfig
from companion.replay import add_measurements, replay
from estimator import (
    AttitudeSample, Estimator, EstimatorConfig, FixQuality, GnssFix, ImuSample, MagSample, NavState, synthetic,
)
from links import FcStatus
from links.base import Chunk
from offboard import (
    GeometricConfig, GeometricController, HoverTrajectory, Pilot, PilotCommand, PilotConfig, ThrustModel, VehicleParams,
)

ROOT = Path(__file__).resolve().parents[1]
GNSS_LATENCY = 0.2
SECONDS = 12.0
TICK = 0.01

# --- a test-local link codec: frames [0xA5, kind, length u16] + payload ----------------------

_HEADER = struct.Struct("<BBH")
_SYNC = 0xA5
_IMU = struct.Struct("<7d")  # t, gyro, accel
_ATT = struct.Struct("<5d")  # t, q
_GNSS = struct.Struct("<6dBB?3d")  # position, sigma, fix quality, satellites, has velocity, vel e/n, vel sigma
_MAG = struct.Struct("<3d")  # field (t = arrival - latency, like a serial line without a time stamp)
_KINDS = {1: _IMU, 2: _ATT, 3: _GNSS, 4: _MAG}


def pack(sample) -> bytes:
    if isinstance(sample, ImuSample):
        kind, body = 1, _IMU.pack(sample.t, *sample.gyro, *sample.accel)
    elif isinstance(sample, AttitudeSample):
        kind, body = 2, _ATT.pack(sample.t, *sample.q)
    elif isinstance(sample, GnssFix):
        vel = sample.velocity if sample.velocity is not None else (0.0, 0.0)
        kind, body = 3, _GNSS.pack(*sample.position, *sample.sigma, int(sample.fix_quality), sample.satellites,
                                   sample.velocity is not None, *vel, sample.velocity_sigma or 0.0)
    else:
        kind, body = 4, _MAG.pack(*sample.field)
    return _HEADER.pack(_SYNC, kind, len(body)) + body


class PackedDecoder:
    """Frames across chunk boundaries; GNSS/mag validity time = arrival - latency."""

    def __init__(self, latency: float = 0.0):
        self.latency = latency
        self.counters = {"frames": 0, "bad_bytes": 0}
        self._buf = bytearray()

    def decode(self, t: float, data: bytes) -> list:
        self._buf += data
        out = []
        while len(self._buf) >= _HEADER.size:
            sync, kind, n = _HEADER.unpack_from(self._buf)
            if sync != _SYNC or kind not in _KINDS or n != _KINDS[kind].size:
                del self._buf[0]
                self.counters["bad_bytes"] += 1
                continue
            if len(self._buf) < _HEADER.size + n:
                break
            v = _KINDS[kind].unpack_from(self._buf, _HEADER.size)
            del self._buf[:_HEADER.size + n]
            self.counters["frames"] += 1
            if kind == 1:
                out.append(ImuSample(v[0], np.array(v[1:4]), np.array(v[4:7])))
            elif kind == 2:
                out.append(AttitudeSample(v[0], np.array(v[1:5])))
            elif kind == 3:
                out.append(GnssFix(t - self.latency, np.array(v[0:3]), np.array(v[3:6]), FixQuality(v[6]),
                                   np.array(v[9:11]) if v[8] else None, v[11] if v[8] else None, satellites=v[7]))
            else:
                out.append(MagSample(t - self.latency, np.array(v)))
        return out


def make_decoders() -> dict[str, PackedDecoder]:
    return {"fc": PackedDecoder(), "gnss": PackedDecoder(GNSS_LATENCY), "mag": PackedDecoder()}


LINK = {ImuSample: "fc", AttitudeSample: "fc", GnssFix: "gnss", MagSample: "mag"}


class SimClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclass
class Flight:
    path: Path
    config: EstimatorConfig
    health: dict
    chunks: Counter
    chunk_bytes: Counter
    estimates: int
    ticks_without_state: int
    setpoints: int
    events: Counter
    last_state: object
    enqueue_us: np.ndarray  # per recording call


def fly(path: Path, seconds: float = SECONDS,
        recorder_config: RecorderConfig = RecorderConfig(covariance="full", fsync=False)) -> Flight:
    """The service's data flow on a synthetic run: link chunks (some split mid-frame) are
    decoded live, recorded and fed to the estimator; every 10 ms the estimate used and a
    setpoint are recorded, plus events."""
    spec = synthetic.SyntheticSpec(duration=seconds, gnss_latency=GNSS_LATENCY, gnss_velocity_sigma=0.05, seed=3)
    run = synthetic.generate(spec)
    config = EstimatorConfig(gnss_latency_s=GNSS_LATENCY, history_margin_s=0.15)
    est = Estimator(config)
    live = make_decoders()
    clock = SimClock()
    rec = Recorder(path, {"config": {"estimator": to_table(config)}, "seed": spec.seed}, clock=clock,
                   config=recorder_config)
    chunks, chunk_bytes, events = Counter(), Counter(), Counter()
    estimates = no_state = setpoints = 0
    cost = []
    k, aligned, state = 0, False, None
    for j, (arrival, sample) in enumerate(run.events):
        while k * TICK < arrival:  # control ticks due before this arrival
            t = clock.t = k * TICK
            state = est.state_at(t) if est.aligned else None
            no_state += state is None
            if state is not None:  # what the service does: it records the estimates it uses
                c0 = time.perf_counter()
                rec.estimate(t, state)
                cost.append(time.perf_counter() - c0)
                estimates += 1
                cmd = PilotCommand(t, state.omega, 0.55, np.zeros(3), 8.3, "mpc", 1.25)
                c0 = time.perf_counter()
                rec.setpoint(cmd)
                cost.append(time.perf_counter() - c0)
                setpoints += 1
            if est.aligned and not aligned and state is not None:
                aligned = True
                rec.event(t, "aligned", {"heading_sigma": state.heading_sigma, "unknown": float("nan")})
                events["aligned"] += 1
            k += 1
        link = LINK[type(sample)]
        data = pack(sample)
        pieces = [data[:len(data) // 3], data[len(data) // 3:]] if j % 7 == 0 else [data]
        for piece in pieces:
            clock.t = arrival
            chunk = Chunk(link, arrival, piece, tuple(live[link].decode(arrival, piece)))
            c0 = time.perf_counter()
            rec.chunk(chunk)
            cost.append(time.perf_counter() - c0)
            add_measurements(est, chunk.measurements)
            chunks[link] += 1
            chunk_bytes[link] += len(piece)
    rec.event(clock.t, "stopped", {"estimates": estimates})
    events["stopped"] += 1
    assert rec.close(timeout=60.0)
    return Flight(path, config, rec.health(), chunks, chunk_bytes, estimates, no_state, setpoints, events, state,
                  np.array(cost) * 1e6)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    return fly(tmp_path_factory.mktemp("rec") / "flight.mcap")


def fresh_estimator(path: Path) -> Estimator:
    """The replay estimator, rebuilt from the recording's own metadata (the service's path)."""
    return Estimator(build(EstimatorConfig, recording_metadata(path)["config"]["estimator"]))


# --- tests ----------------------------------------------------------------------------------

def test_replay_reproduces_every_estimate_exactly(flight):
    res = replay(flight.path, make_decoders(), fresh_estimator(flight.path))
    assert res.estimates == flight.estimates > 1000
    assert res.identical and res.exact == res.estimates
    assert res.no_state == 0 and flight.ticks_without_state >= 50  # nothing recorded before alignment
    assert set(res.max_abs_diff) == {"p", "v", "q", "omega", "gyro_bias", "accel_bias", "covariance_diagonal",
                                     "covariance"}
    assert all(d == 0.0 for d in res.max_abs_diff.values())
    assert res.chunks == dict(flight.chunks) and res.bytes == dict(flight.chunk_bytes)
    assert res.measurements["GnssFix"] > 50 and res.measurements["ImuSample"] == int(SECONDS * 400) + 1
    assert all(c["bad_bytes"] == 0 for c in res.decoder_counters.values())
    assert not res.truncated and res.error is None
    # plot arrays: the last row is the live loop's last estimate
    assert res.t.shape == (flight.estimates,) and res.replayed["p"].shape == (flight.estimates, 3)
    assert res.replayed["covariance_diagonal"].shape == (flight.estimates, 15)
    assert np.array_equal(res.replayed["p"][-1], flight.last_state.p)
    assert np.array_equal(res.recorded["covariance_diagonal"], res.replayed["covariance_diagonal"])


def test_replay_detects_a_divergence(flight):
    """Negative controls: without the magnetometer the filter aligns another way (in motion,
    from GNSS) and its estimates differ; with another configuration they differ too."""
    decoders = make_decoders()
    del decoders["mag"]
    res = replay(flight.path, decoders, fresh_estimator(flight.path))
    assert res.skipped_chunks == {"mag": flight.chunks["mag"]}
    assert not res.identical and res.exact < res.estimates
    other = Estimator(EstimatorConfig(gnss_latency_s=GNSS_LATENCY, history_margin_s=0.15, attitude_interval_s=0.08))
    res = replay(flight.path, make_decoders(), other)
    assert not res.identical and res.exact < res.estimates
    assert res.max_abs_diff["q"] > 0.0 and res.max_abs_diff["covariance"] > 0.0


def test_replay_of_nothing_comparable_is_not_identical(flight, tmp_path):
    """Raw chunks but no estimate, setpoint or decision: nothing was compared, which must
    not pass for a reproduced flight (``companion replay`` exits non-zero on it)."""
    path = tmp_path / "raw_only.mcap"
    rec = Recorder(path, {"config": {}}, clock=SimClock(), config=RecorderConfig(fsync=False))
    for r in list(read_recording(flight.path))[:200]:
        if isinstance(r, RawRecord):
            rec.chunk(Chunk(r.link, r.t, r.data, ()))
    assert rec.close(timeout=10.0)
    res = replay(path, make_decoders(), fresh_estimator(flight.path))
    assert res.compared == 0 and sum(res.chunks.values()) > 0 and not res.identical


def test_close_flushes_everything(flight):
    h = flight.health
    expected = sum(flight.chunks.values()) + flight.estimates + flight.setpoints + sum(flight.events.values())
    assert h["state"] == "closed"
    assert h["enqueued"] == h["records"] == expected
    assert h["lost"] == h["encode_errors"] == h["write_errors"] == h["after_close"] == 0
    assert h["non_finite"] == 1  # the NaN in the "aligned" event
    assert h["file_bytes"] == flight.path.stat().st_size
    reader = read_recording(flight.path)
    kinds = Counter(type(r).__name__ for r in reader)
    assert reader.complete and not reader.truncated
    assert kinds == {"RawRecord": sum(flight.chunks.values()), "EstimateRecord": flight.estimates,
                     "PilotCommand": flight.setpoints, "EventRecord": sum(flight.events.values())}
    # a standard MCAP reader agrees (summary statistics, indexed reading)
    with flight.path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary.statistics.message_count == expected
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {"/raw/fc", "/raw/gnss", "/raw/mag", "/estimate", "/setpoint", "/event"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes) and len(summary.chunk_indexes) > 10


def test_records_decode_in_file_order(flight):
    records = list(read_recording(flight.path))
    raw = [r for r in records if isinstance(r, RawRecord)]
    seqs = {link: [r.seq for r in raw if r.link == link] for link in flight.chunks}
    assert all(s == list(range(len(s))) for s in seqs.values())
    assert all(a.t <= b.t for a, b in zip(raw, raw[1:]))
    ev = [r for r in records if isinstance(r, EventRecord)]
    assert ev[0].kind == "aligned" and ev[0].detail["unknown"] is None and ev[-1].kind == "stopped"
    sp = next(r for r in records if isinstance(r, SetpointRecord))
    assert sp.source == "mpc" and sp.thrust_normalized == 0.55 and sp.body_rates.shape == (3,)
    est = [r for r in records if isinstance(r, EstimateRecord)]
    assert len(est) == flight.estimates and est[-1].covariance.shape == (15, 15)
    assert np.array_equal(est[-1].p, flight.last_state.p) and np.array_equal(est[-1].q, flight.last_state.q)
    assert np.array_equal(est[-1].covariance, flight.last_state.covariance)


def test_no_nan_or_infinity_in_any_message(flight):
    with flight.path.open("rb") as f:
        for _, _, msg in make_reader(f).iter_messages(log_time_order=False):
            json.loads(msg.data, parse_constant=_reject)  # NaN, Infinity, -Infinity


def _reject(token: str):
    raise AssertionError(f"{token} in a message")


def test_metadata_round_trip(flight):
    meta = recording_metadata(flight.path)
    assert meta["seed"] == 3 and meta["recording"]["format"] == 1
    assert meta["recording"]["versions"]["mcap"] and meta["recording"]["compression"] == "zstd"
    rebuilt = build(EstimatorConfig, meta["config"]["estimator"])
    # json text compares NaN fields (the unfitted magnetometer calibration) too
    assert json.dumps(to_table(rebuilt)) == json.dumps(to_table(flight.config))
    assert rebuilt.gnss_latency_s == GNSS_LATENCY


def test_inspect_summary(flight):
    s = inspect_recording(flight.path)
    assert s["complete"] and not s["truncated"]
    assert s["links"] == {k: {"chunks": flight.chunks[k], "bytes": flight.chunk_bytes[k]} for k in sorted(flight.chunks)}
    assert s["estimates"] == flight.estimates
    assert s["setpoints"] == flight.setpoints and s["setpoint_sources"] == {"mpc": flight.setpoints}
    assert s["events"] == dict(flight.events)
    assert s["records"]["/raw/fc"] == flight.chunks["fc"]
    assert s["duration_s"] == pytest.approx(SECONDS + GNSS_LATENCY, abs=0.05)  # to the last delayed fix
    assert s["metadata_keys"] == ["config", "recording", "seed"]
    mb_per_min = s["file_bytes"] / s["duration_s"] * 60 / 1e6
    print(f"\nrecording: {s['file_bytes'] / 1e3:.0f} kB for {s['duration_s']:.1f} s = {mb_per_min:.1f} MB/min "
          f"(400 Hz IMU, 50 Hz attitude, 100 Hz estimates with full covariance and setpoints)")


def test_truncated_copy_replays_its_readable_prefix(flight, tmp_path):
    data = flight.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.55)])
    reader = read_recording(cut)
    n = sum(1 for _ in reader)
    assert reader.truncated and not reader.complete and reader.error
    assert n == reader.records > 0
    res = replay(cut, make_decoders(), fresh_estimator(cut))
    assert res.truncated and 0.3 * flight.estimates < res.estimates < 0.6 * flight.estimates
    assert res.identical and all(d == 0.0 for d in res.max_abs_diff.values())
    s = inspect_recording(cut)
    assert s["truncated"] and s["estimates"] == res.estimates
    # cut inside the header / empty: nothing readable, reported, no exception
    for size in (40, 8, 0):
        cut.write_bytes(data[:size])
        reader = read_recording(cut)
        assert list(reader) == [] and reader.truncated
        assert recording_metadata(cut) == {}
    cut.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError):
        list(read_recording(cut))


def test_killed_writer_leaves_a_readable_file(tmp_path):
    """SIGKILL the writing process: everything up to the last flush is readable."""
    path = tmp_path / "killed.mcap"
    child = (
        "import sys, time\n"
        "from companion.recording import Recorder, RecorderConfig\n"
        "from links.base import Chunk\n"
        "r = Recorder(sys.argv[1], {'run': 'killed'}, config=RecorderConfig(flush_interval_s=0.05, fsync=False))\n"
        "end = time.monotonic() + 20.0\n"
        "i = 0\n"
        "while time.monotonic() < end:\n"
        "    r.chunk(Chunk('gnss', i * 0.1, b'$GNGGA,%d*00\\r\\n' % i))\n"
        "    i += 1\n"
        "    if i == 300:\n"
        "        print('ready', flush=True)\n"
        "    time.sleep(0.001)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", child, str(path)], stdout=subprocess.PIPE, cwd=ROOT, env=env)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        assert ready and proc.stdout.readline().strip() == b"ready"
        time.sleep(0.3)
    finally:
        proc.kill()
        proc.wait(10.0)
        proc.stdout.close()
    reader = read_recording(path)
    records = list(reader)
    assert reader.truncated and not reader.complete
    assert len(records) >= 300
    assert [r.seq for r in records] == list(range(len(records)))
    assert all(r.data == b"$GNGGA,%d*00\r\n" % r.seq and r.t == r.seq * 0.1 for r in records)
    assert recording_metadata(path)["run"] == "killed"


def test_floats_round_trip_bit_for_bit(tmp_path):
    rng = np.random.default_rng(1)
    bits = rng.integers(0, np.iinfo(np.uint64).max, 100000, dtype=np.uint64, endpoint=True)
    x = bits.view(np.float64)
    x = x[np.isfinite(x)]
    special = np.array([0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 0.1, 1 / 3, 1e16,
                        -1e-300, 2.0 ** 53 + 2, math.pi])
    x = np.concatenate([special, x])
    assert np.array_equal(np.array(json.loads(json.dumps(x.tolist()))).view(np.uint64), x.view(np.uint64))
    # and through the recorder's own encoding: estimates (numbers and the base64 covariance)
    # and raw arrival times
    rows = x[:21 * 300].reshape(300, 21)
    covs = x[21 * 300:246 * 300].reshape(300, 15, 15)
    path = tmp_path / "floats.mcap"
    with Recorder(path, {}, config=RecorderConfig(covariance="full", fsync=False)) as rec:
        for r, P in zip(rows, covs):
            rec.estimate(r[0], NavState(r[0], r[1:4], r[4:7], r[7:11], r[11:14], r[14:17], r[17:20], covariance=P))
            rec.chunk(Chunk("x", r[20], r.tobytes()))
    got = list(read_recording(path))
    est = [g for g in got if isinstance(g, EstimateRecord)]
    raw = [g for g in got if isinstance(g, RawRecord)]
    assert len(est) == len(raw) == 300
    back = np.array([np.concatenate([[e.t], *(getattr(e, f) for f in
                                              ("p", "v", "q", "omega", "gyro_bias", "accel_bias"))]) for e in est])
    assert np.array_equal(back.view(np.uint64), rows[:, :20].view(np.uint64))
    got_P = np.array([e.covariance for e in est])
    assert np.array_equal(got_P.view(np.uint64), covs.view(np.uint64))
    diag = np.array([e.covariance_diagonal for e in est])
    assert np.array_equal(diag.view(np.uint64), np.diagonal(covs, axis1=1, axis2=2).view(np.uint64))
    assert all(a.t == r[20] and a.data == r.tobytes() for a, r in zip(raw, rows))


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_read_back_and_survive_truncation(tmp_path, compression):
    path = tmp_path / f"{compression}.mcap"
    with Recorder(path, {"c": compression},
                  config=RecorderConfig(compression=compression, flush_interval_s=0.01, fsync=False)) as rec:
        for i in range(3000):
            rec.chunk(Chunk("fc", i * 0.0025, struct.pack("<3d", i, i * 0.5, -i)))
            if i % 500 == 0:  # pauses: the writer flushes, so the file has several MCAP chunks
                time.sleep(0.03)
    records = list(read_recording(path))
    assert [r.seq for r in records] == list(range(3000))
    with path.open("rb") as f:
        assert {ci.compression for ci in make_reader(f).get_summary().chunk_indexes} == {
            "" if compression == "none" else compression}
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    reader = read_recording(cut)
    prefix = list(reader)
    assert reader.truncated and 0 < len(prefix) < 3000 and [r.seq for r in prefix] == list(range(len(prefix)))
    assert recording_metadata(cut)["c"] == compression


def test_queue_grows_past_high_water_without_dropping(tmp_path, caplog):
    """A stalled writer: the queue grows, the health warns, nothing is lost."""
    gate = threading.Event()
    main = threading.get_ident()

    def clock() -> float:  # the writer thread stalls on its first clock read until released
        if threading.get_ident() != main:
            gate.wait(10.0)
        return 0.0

    path = tmp_path / "stall.mcap"
    rec = Recorder(path, {}, clock=clock, config=RecorderConfig(queue_high_water=50, fsync=False))
    for i in range(500):
        rec.chunk(Chunk("fc", i * 0.0025, bytes(range(60))))
    assert rec.health()["queue_depth"] == 500
    with caplog.at_level("WARNING", logger="companion.recording"):
        gate.set()
        assert rec.close(timeout=30.0)
    h = rec.health()
    assert h["queue_depth_max"] >= 500 and h["high_water_events"] == 1
    assert h["records"] == h["enqueued"] == 500 and h["lost"] == 0
    assert any("behind" in r.getMessage() for r in caplog.records)
    assert sum(1 for _ in read_recording(path)) == 500
    rec.chunk(Chunk("fc", 9.0, b"late"))
    assert rec.health()["after_close"] == 1


def test_disk_error_is_counted_not_raised(tmp_path, monkeypatch):
    import companion.recording as recording

    rec = Recorder(tmp_path / "err.mcap", {}, config=RecorderConfig(fsync=True))

    def fail(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recording.os, "fsync", fail)
    for i in range(100):
        rec.chunk(Chunk("fc", i * 0.01, b"abc"))
    assert rec.close(timeout=30.0)
    h = rec.health()
    assert h["state"] == "failed" and h["write_errors"] == 1
    assert h["lost"] + h["records"] == h["enqueued"] == 100


def test_unencodable_event_is_counted_and_skipped(tmp_path):
    path = tmp_path / "enc.mcap"
    with Recorder(path, {}, config=RecorderConfig(fsync=False)) as rec:
        rec.event(1.0, "bad", {"object": object()})
        rec.event(2.0, "good", {"array": np.arange(3), "flag": np.bool_(True)})
    assert rec.health()["encode_errors"] == 1 and rec.health()["records"] == 1
    (ev,) = list(read_recording(path))
    assert ev.kind == "good" and ev.detail == {"array": [0, 1, 2], "flag": True}


def test_reserved_metadata_key_and_unwritable_path(tmp_path):
    with pytest.raises(ValueError):
        Recorder(tmp_path / "x.mcap", {"recording": 1})
    with pytest.raises(OSError):
        Recorder(tmp_path / "no" / "such" / "dir.mcap", {})


def _percentiles(us: np.ndarray) -> str:
    return f"median {np.median(us):.2f} / p99 {np.percentile(us, 99):.1f} / max {us.max():.0f} us"


def test_enqueue_cost_and_writer_throughput(flight, tmp_path):
    """Reported, not asserted tightly: µs per recording call (the control thread's cost,
    including waits for the GIL while the writer thread runs) and per record written."""
    rng = np.random.default_rng(2)
    state = NavState(1.0, rng.normal(size=3), rng.normal(size=3), np.array([1.0, 0, 0, 0]),
                     covariance=rng.normal(size=(15, 15)))
    cmd = PilotCommand(1.0, np.zeros(3), 0.5, np.zeros(3), 8.0, "mpc", 1.0)
    chunk = Chunk("fc", 1.0, bytes(80))
    rec = Recorder(tmp_path / "cost.mcap", {}, config=RecorderConfig(fsync=False))
    n = 4000
    clock = time.perf_counter
    calls = []
    t0 = clock()
    for i in range(n):
        c0 = clock()
        if i % 2:
            rec.chunk(chunk)
        elif i % 4:
            rec.estimate(1.0, state)
        else:
            rec.setpoint(cmd)
        calls.append(clock() - c0)
    assert rec.close(timeout=60.0)
    per_record = (clock() - t0) / n * 1e6
    calls = np.array(calls) * 1e6
    print(f"\nenqueue: {_percentiles(calls)} per call (in the flight: {_percentiles(flight.enqueue_us)}; "
          f"queue depth max {flight.health['queue_depth_max']}); writer: {per_record:.1f} us/record "
          f"(2:1:1 chunks/estimates/setpoints)")
    assert np.median(calls) < 100.0 and np.median(flight.enqueue_us) < 100.0
    assert rec.health()["records"] == n


def test_default_config_replays_exactly_with_the_diagonal(tmp_path):
    """The default recording (covariance diagonal only) also replays exactly."""
    f = fly(tmp_path / "diag.mcap", seconds=6.0, recorder_config=RecorderConfig(fsync=False))
    res = replay(f.path, make_decoders(), fresh_estimator(f.path))
    assert res.estimates == f.estimates and res.identical and res.no_state == 0
    assert "covariance" not in res.max_abs_diff and res.max_abs_diff["covariance_diagonal"] == 0.0
    last = [r for r in read_recording(f.path) if isinstance(r, EstimateRecord)][-1]
    assert last.covariance is None and last.covariance_diagonal.shape == (15,)


# --- damage: one flipped bit costs one chunk --------------------------------------------------

def _chunk_layout(path: Path) -> list[tuple[int, int, int]]:
    """(offset, length, messages) of every chunk, from the file's own summary index."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        layout = []
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + 9)  # past the opcode and the length
            records = breakup_chunk(McapChunk.read(ReadDataStream(f)))
            layout.append((ci.chunk_start_offset, ci.chunk_length, sum(isinstance(r, Message) for r in records)))
    return layout


def _keys(records) -> list[tuple]:
    return [(type(r).__name__, r.t, getattr(r, "link", None)) for r in records]


@pytest.fixture(scope="module")
def chunked(tmp_path_factory) -> Path:
    """A real recording by the recorder, with a chunk every ~8 kB (a long flight's many
    chunks, in a few seconds)."""
    config = RecorderConfig(covariance="diagonal", fsync=False, chunk_size_bytes=8192)
    return fly(tmp_path_factory.mktemp("damage") / "chunked.mcap", seconds=4.0, recorder_config=config).path


@pytest.mark.parametrize("where", ["middle", "header"])
def test_one_flipped_bit_in_any_chunk_costs_only_that_chunk(chunked, tmp_path, where):
    """Every chunk of a real recording in turn gets one bit flipped, in its compressed data
    (the CRC or the decompressor finds it) or in its length field (the framing is lost and
    the reader resynchronises on the next chunk): every other chunk's messages are read,
    in order, and the damage is reported."""
    data = chunked.read_bytes()
    original = _keys(read_recording(chunked))
    layout = _chunk_layout(chunked)
    assert len(layout) >= 16 and sum(n for *_, n in layout) == len(original)
    before = 0
    for offset, length, n in layout:
        at = offset + length // 2 if where == "middle" else offset + 1 + 5  # a high byte of the length
        damaged = bytearray(data)
        damaged[at] ^= 0x10
        path = tmp_path / "damaged.mcap"
        path.write_bytes(bytes(damaged))
        reader = read_recording(path)
        got = _keys(reader)
        assert got == original[:before] + original[before + n:], (offset, len(got), len(original) - n)
        assert reader.corrupt_chunks == 1 and reader.corrupt_bytes >= length and reader.complete
        assert f"bytes {offset}-" in reader.error
        s = inspect_recording(path)
        assert s["corrupt_chunks"] == 1 and s["estimates"] == sum(k[0] == "EstimateRecord" for k in got)
        before += n


def test_damaged_metadata_length_loses_the_metadata_not_the_flight(chunked, tmp_path):
    data = bytearray(chunked.read_bytes())
    original = _keys(read_recording(chunked))
    metadata_at = 8
    while data[metadata_at] != 0x0C:  # walk the records (opcode, length u64, content) to the metadata
        metadata_at += 9 + int.from_bytes(data[metadata_at + 1:metadata_at + 9], "little")
    data[metadata_at + 1 + 6] ^= 0x01
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    reader = read_recording(path)
    assert _keys(reader) == original and reader.corrupt_chunks == 1 and reader.complete
    assert recording_metadata(path) == {}


def test_bit_flip_in_a_cut_file_keeps_the_chunks_before_and_after(chunked, tmp_path):
    """No summary (the writer was killed): the channels are known from the chunks that
    announced them; the damaged chunk is skipped, the cut ends the reading as a truncation."""
    data = chunked.read_bytes()
    layout = _chunk_layout(chunked)
    cut = bytearray(data[:layout[-2][0] + 10])  # into the last-but-one chunk
    offset, length, _ = layout[5]
    cut[offset + length // 2] ^= 0x04
    path = tmp_path / "cut.mcap"
    path.write_bytes(bytes(cut))
    reader = read_recording(path)
    got = _keys(reader)
    expected = sum(n for i, (*_, n) in enumerate(layout[:-2]) if i != 5)
    assert len(got) == expected and reader.corrupt_chunks == 1 and reader.truncated and not reader.complete

# --- replay of the companion core: setpoints and decisions -------------------------------

class _HeartbeatDecoder:
    """Test-local FC heartbeat: b"A" or b"D" (armed / disarmed) followed by the mode name."""

    counters: dict = {}

    def decode(self, t: float, data: bytes) -> list:
        return [FcStatus(t, data[:1] == b"A", data[1:].decode(), 0, 0)]


def _replay_core(settle_s: float = 0.5):
    params = VehicleParams()
    pilot = Pilot(GeometricController(params, GeometricConfig()), params, ThrustModel(),
                  Estimator(EstimatorConfig(gnss_latency_s=GNSS_LATENCY, history_margin_s=0.15)),
                  PilotConfig(solve_budget_ms=None))
    mission = MissionConfig(start="auto", settle_s=settle_s, stream_before_offboard_s=0.3, command_retry_s=0.1,
                            ready_heading_sigma_deg=30.0, min_start_fix="none")
    failsafe = FailsafeConfig(min_flight_fix="none", tracking_error_max_m=100.0)
    return CompanionCore(pilot, HoverTrajectory((0.0, 0.0, 1.0), 3.0), mission, failsafe, heartbeat_timeout_s=2.0)


def _core_flight(path: Path, seconds: float = 8.0):
    """The service's order of recording around a core (``Service.tick``): chunks as
    ingested; per tick the estimate, the setpoint flown, the event. The FC obeys."""
    run = synthetic.generate(synthetic.SyntheticSpec(duration=seconds, gnss_latency=GNSS_LATENCY, seed=3))
    core, live = _replay_core(), make_decoders()
    rec = Recorder(path, {"config": {}}, clock=SimClock(), config=RecorderConfig(fsync=False))
    armed, mode, k, seen = False, "POSCTL", 0, Counter()

    def chunk(link: str, t: float, data: bytes, decoder) -> None:
        c = Chunk(link, t, data, tuple(decoder.decode(t, data)))
        rec.chunk(c)
        for m in c.measurements:
            core.ingest(m, t)

    for arrival, sample in run.events:
        while k * TICK < arrival:
            t = k * TICK
            if k % 10 == 0:
                chunk("hb", t, (b"A" if armed else b"D") + mode.encode(), _HeartbeatDecoder())
            a = core.tick(t)
            if a.estimate is not None:
                rec.estimate(t, a.estimate)
            if a.setpoint is not None and a.setpoint.command is not None:
                rec.setpoint(a.setpoint.command)
                seen["setpoints"] += 1
            if a.event is not None:
                rec.event(t, a.event.kind, a.event.detail)
                seen[a.event.kind] += 1
            armed = armed or "arm" in a.commands
            mode = "OFFBOARD" if armed and "start_offboard" in a.commands else mode
            k += 1
        chunk(LINK[type(sample)], arrival, pack(sample), live[LINK[type(sample)]])
    assert rec.close(timeout=60.0)
    return seen


def test_replay_of_a_core_reproduces_setpoints_and_decisions_and_detects_a_change(tmp_path):
    path = tmp_path / "core.mcap"
    seen = _core_flight(path)
    assert seen["takeoff"] == 1 and seen["setpoints"] > 100
    decoders = {**make_decoders(), "hb": _HeartbeatDecoder()}
    res = replay(path, decoders, core=_replay_core())
    assert res.identical, res.first_divergence
    assert res.setpoints == res.setpoints_exact == seen["setpoints"] and res.setpoints_fallback == 0
    assert res.decisions == res.decisions_exact >= 4 and res.exact == res.estimates > 100
    # A director configured otherwise (settle 0.6 s) flies another reference: caught.
    res = replay(path, {**make_decoders(), "hb": _HeartbeatDecoder()}, core=_replay_core(settle_s=0.6))
    assert not res.identical and res.first_divergence is not None
    assert res.exact == res.estimates  # the estimator saw the same data
