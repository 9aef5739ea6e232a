"""Bad input for the recording reader (``read_recording``, ``replay``, ``inspect_recording``,
``recording_metadata``), property-based (issue 6).

Inputs: real recordings (FC MAVLink chunks, estimates with the full covariance, setpoints,
events; zstd, lz4 and uncompressed, small chunks) bit-flipped, overwritten, truncated,
spliced and followed by random bytes; random bytes with and without the MCAP magic; and
crafted files — structurally valid MCAP, chunked or not, whose messages are valid records
mixed with malformed ones (cut or non-UTF-8 JSON, NaN/huge/absurd values, wrong types and
shapes, missing fields, invalid base64, deep nesting, unknown channels and topics) and
whose metadata values are malformed JSON, or whose chunks claim to decompress to more
than a recording can hold.

Contract: a file that does not start with the MCAP magic (or a prefix of it) raises
``ValueError("…: not an MCAP file")``, and nothing else is ever raised; reading ends
(damage ends it like a truncation: ``truncated``, ``error``); every message that does not
decode to a valid record is counted (``bad_records``) and skipped; what comes out has a
finite time and the documented types and shapes, so replay never feeds NaN time to a
decoder. ``tools/fuzz_mavlink.py`` runs these cases at 10⁵ scale.
"""
from __future__ import annotations

import base64
import json
import math
import random
import struct
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer
from pymavlink.dialects.v20 import common as mavlink
from test_fuzz_nmea import fast

from companion.recording import (
    MAX_CHUNK_BYTES, EstimateRecord, EventRecord, RawRecord, Recorder, RecorderConfig, SetpointRecord,
    inspect_recording, read_recording, recording_metadata,
)
from companion.replay import replay
from estimator import NavState
from links.base import Chunk
from links import FcDecoder
from offboard import PilotCommand

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
COMPRESSIONS = ("zstd", "lz4", "none")
TIME_LIMIT_S = 10.0
"""Per case and call: far above the measured (≤ 50 ms for these files)."""


# --- sample recordings -------------------------------------------------------------------

def write_sample(path: Path, compression: str, seconds: float = 1.0) -> None:
    """A recording like the service's: FC chunks (HEARTBEAT, HIGHRES_IMU, ATTITUDE_QUATERNION
    at 100 Hz), estimates with the full covariance, setpoints and events; 4 kB chunks."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    clock = [0.0]
    rec = Recorder(path, {"config": {"links": {"fc": {"connection": "udpin://0.0.0.0:14540"}}}, "seed": 3},
                   clock=lambda: clock[0],
                   config=RecorderConfig(compression=compression, covariance="full", fsync=False,
                                         chunk_size_bytes=4096))
    rng = np.random.default_rng(0)
    for k in range(int(seconds * 100)):
        t = clock[0] = 10.0 + k * 0.01
        msgs = [mavlink.MAVLink_highres_imu_message(int(t * 1e6), 0.1, 0.0, -9.81, *rng.normal(0, 0.01, 3),
                                                    0, 0, 0, 0, 0, 0, 25.0, 0x1FFF, 0),
                mavlink.MAVLink_attitude_quaternion_message(int(t * 1e3), 1.0, 0.0, 0.0, 0.0, 0, 0, 0)]
        if k % 100 == 0:
            msgs.insert(0, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        data = b""
        for m in msgs:
            data += m.pack(mav)
            mav.seq = (mav.seq + 1) % 256
        rec.chunk(Chunk("fc", t, data))
        P = np.diag(rng.uniform(1e-4, 1.0, 15))
        rec.estimate(t, NavState(t, rng.normal(size=3), rng.normal(size=3), np.array([1.0, 0, 0, 0]),
                                 covariance=P))
        rec.setpoint(PilotCommand(t, rng.normal(size=3), 0.55, np.zeros(3), 8.3, "mpc", 1.2))
        if k % 25 == 0:
            rec.event(t, "tick", {"k": k, "nan": math.nan})
    assert rec.close(timeout=30.0)


_SAMPLES: dict[str, bytes] = {}


def samples(directory: Path, seconds: float = 1.0) -> dict[str, bytes]:
    """The sample recordings' bytes by compression (written by the first call in a process)."""
    if not _SAMPLES:
        for compression in COMPRESSIONS:
            path = directory / f"sample_{compression}.mcap"
            path.unlink(missing_ok=True)
            write_sample(path, compression, seconds)
            _SAMPLES[compression] = path.read_bytes()
    return _SAMPLES


# --- corruption and crafted files ---------------------------------------------------------

def corrupt_file(data: bytes, rng: random.Random, mode: str) -> bytes:
    """``flip``: 1-3 bits; ``overwrite``: 4-60 random bytes anywhere; ``truncate``; ``splice``:
    a slice inserted again elsewhere; ``tail``: cut and followed by random bytes;
    ``header_only``: the first 8-200 bytes."""
    buf = bytearray(data)
    if mode == "flip":
        for _ in range(rng.randint(1, 3)):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
    elif mode == "overwrite":
        for _ in range(rng.randint(4, 60)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
    elif mode == "truncate":
        del buf[rng.randrange(len(buf)):]
    elif mode == "splice":
        a, b = rng.randrange(len(buf)), rng.randrange(len(buf))
        buf[a:a] = buf[b:b + rng.randint(1, 2000)]
    elif mode == "tail":
        buf = buf[:rng.randrange(len(buf))] + rng.randbytes(rng.randint(1, 3000))
    else:
        buf = buf[:rng.randint(8, 200)]
    return bytes(buf)


CORRUPTIONS = ("flip", "overwrite", "truncate", "splice", "tail", "header_only")


def _j(obj) -> bytes:
    return json.dumps(obj).encode()


def _valid(rng: random.Random, topic: str) -> bytes:
    t = rng.uniform(0, 100)
    if topic.startswith("/raw/"):
        return _j({"t": t, "data": base64.b64encode(rng.randbytes(rng.randint(0, 300))).decode()})
    if topic == "/estimate":
        d = {"t": t, **{k: [rng.gauss(0, 1) for _ in range(3)] for k in ("p", "v", "omega", "gyro_bias",
                                                                          "accel_bias")},
             "q": [1.0, 0.0, 0.0, 0.0], "covariance_diagonal": [1.0] * 15}
        if rng.random() < 0.5:
            d["covariance"] = base64.b64encode(np.eye(15).astype("<f8").tobytes()).decode()
        if rng.random() < 0.2:
            d["p"][0] = None  # how the recorder writes a NaN
        return _j(d)
    if topic == "/setpoint":
        return _j({"t": t, "body_rates": [0.1, 0.2, 0.3], "thrust_normalized": 0.5, "angular_accel": [0, 0, 0],
                   "thrust": 8.0, "source": "mpc", "solve_ms": 1.0})
    return _j({"t": t, "kind": "armed", "detail": {"x": 1}})


_MALFORMED = (
    lambda rng, d: d[: rng.randrange(len(d))],  # cut
    lambda rng, d: d + b"}",
    lambda rng, d: b"\xff\xfe" + d,  # not UTF-8
    lambda rng, d: d.replace(b'"t": ', b'"t": NaN, "x": ', 1),  # t NaN (Python's json reads NaN)
    lambda rng, d: d.replace(b'"t": ', b'"t": Infinity, "x": ', 1),
    lambda rng, d: d.replace(b'"t": ', b'"t": 1' + b"0" * 400 + b', "x": ', 1),  # an int no float holds
    lambda rng, d: d.replace(b'"t": ', b'"t": null, "x": ', 1),
    lambda rng, d: d.replace(b'"t": ', b'"t": "soon", "x": ', 1),
    lambda rng, d: d.replace(b'"t": ', b'"t": [1, 2], "x": ', 1),
    lambda rng, d: d.replace(b'"t": ', b'"u": ', 1),  # missing t
    lambda rng, d: b"[" * 100_000 + b"]" * 100_000,  # deeper than the parser recurses
    lambda rng, d: b"[1, 2, 3]",
    lambda rng, d: b'"a string"',
    lambda rng, d: b"1e999",
    lambda rng, d: b"",
    lambda rng, d: _replace_field(d, rng.choice(("data", "p", "q", "covariance", "covariance_diagonal",
                                                 "body_rates", "angular_accel", "thrust_normalized",
                                                 "source", "kind", "detail", "solve_ms", "thrust", "v",
                                                 "omega", "gyro_bias", "accel_bias")),
                                  rng.choice(("!!notbase64", 5, None, [1, 2], [[1, 2, 3]], "abc", {"a": 1},
                                              [1] * 16, base64.b64encode(b"\0" * 80).decode(),
                                              base64.b64encode(b"\0" * 12 * 8).decode(), True, [])), rng),
)


def _replace_field(d: bytes, name: str, value, rng: random.Random) -> bytes:
    obj = json.loads(d)
    obj[name] = value
    if rng.random() < 0.3:
        obj.pop(rng.choice(list(obj)))
    return _j(obj)


def _is_valid(topic: str, data: bytes) -> bool:
    """What the reader must accept, decided independently of it: JSON of an object with
    every required field of the right type and shape, and a finite time."""
    try:
        d = json.loads(data)
    except (ValueError, RecursionError):
        return False
    if not isinstance(d, dict) or not _number(d.get("t")) or not math.isfinite(d["t"]):
        return False
    if topic.startswith("/raw/"):
        return isinstance(d.get("data"), str) and _base64(d["data"]) is not None
    if topic == "/estimate":
        if not (all(_vector(d.get(k), 3) for k in ("p", "v", "omega", "gyro_bias", "accel_bias"))
                and _vector(d.get("q"), 4)):
            return False
        if d.get("covariance_diagonal") is not None and not _vector(d["covariance_diagonal"], None):
            return False
        full = d.get("covariance")
        if full is None:
            return True
        raw = _base64(full) if isinstance(full, str) else None
        return raw is not None and len(raw) > 0 and math.isqrt(len(raw) // 8) ** 2 * 8 == len(raw)
    if topic == "/setpoint":
        return (_vector(d.get("body_rates"), 3) and _vector(d.get("angular_accel"), 3)
                and all(k in d and (d[k] is None or _number(d[k])) for k in ("thrust_normalized", "thrust", "solve_ms"))
                and isinstance(d.get("source"), str))
    return isinstance(d.get("kind"), str) and isinstance(d.get("detail"), dict)


def _base64(s: str) -> bytes | None:
    try:
        return base64.b64decode(s, validate=True)
    except ValueError:
        return None


def _number(x) -> bool:
    """A JSON number a float holds (not a bool, not an integer beyond a float's range)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        float(x)
    except OverflowError:
        return False
    return True


def _vector(x, n: int | None) -> bool:
    """A list of ``n`` (any number if None) numbers or nulls (NaN as the recorder writes it)."""
    return isinstance(x, list) and (n is None or len(x) == n) and all(v is None or _number(v) for v in x)


TOPICS = ("/raw/fc", "/raw/gnss", "/estimate", "/setpoint", "/event", "/unknown")


def crafted_file(rng: random.Random) -> tuple[bytes, Counter]:
    """A structurally valid MCAP file (chunked or not, any compression) of valid and
    malformed messages, some on channels never registered, metadata entries some of
    which are not JSON; returns it and what the reader must count: ``valid`` records,
    ``bad`` messages, ``metadata`` entries that are JSON."""
    import io
    buf = io.BytesIO()
    writer = Writer(buf, chunk_size=rng.choice((256, 4096, 1 << 20)), use_chunking=rng.random() < 0.7,
                    compression=rng.choice((CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE)))
    writer.start()
    good_meta = {f"k{i}": json.dumps(rng.random()) for i in range(rng.randint(0, 3))}
    bad_meta = {f"b{i}": rng.choice(("{", "nan?", "", "[" * 50_000)) for i in range(rng.randint(0, 2))}
    writer.add_metadata("companion", {**good_meta, **bad_meta})
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = {topic: writer.register_channel(topic, "json", schema) for topic in TOPICS}
    expect = Counter(metadata=len(good_meta))
    for seq in range(rng.randint(0, 60)):
        topic = rng.choice(TOPICS)
        data = _valid(rng, topic if topic != "/unknown" else "/event")
        if rng.random() < 0.5:
            data = rng.choice(_MALFORMED)(rng, data)
        channel = channels[topic] if rng.random() < 0.95 else 1000 + rng.randrange(10)
        writer.add_message(channel, log_time=seq, data=data, publish_time=seq, sequence=seq)
        if topic == "/unknown" and channel < 1000:
            continue  # a topic this version does not know: skipped, not bad
        expect["valid" if channel < 1000 and _is_valid(topic, data) else "bad"] += 1
    writer.finish()
    return buf.getvalue(), expect


# --- checks ------------------------------------------------------------------------------

class CheckingEstimator:
    """Replay's estimator: asserts every input is finite in time, and answers every query
    with a fixed 15-state estimate, so replay compares every recorded estimate."""

    def __init__(self) -> None:
        self.added = 0

    def add(self, m) -> None:
        assert math.isfinite(m.t)
        self.added += 1

    def state_at(self, t: float) -> NavState:
        assert math.isfinite(t)
        return NavState(t, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), covariance=np.eye(15))


def check_record(r) -> None:
    assert math.isfinite(r.t)
    if isinstance(r, RawRecord):
        assert isinstance(r.data, bytes) and isinstance(r.link, str)
    elif isinstance(r, EstimateRecord):
        assert all(getattr(r, k).shape == (3,) for k in ("p", "v", "omega", "gyro_bias", "accel_bias"))
        assert r.q.shape == (4,)
        assert r.covariance_diagonal is None or r.covariance_diagonal.ndim == 1
        assert r.covariance is None or r.covariance.shape == (len(r.covariance), len(r.covariance))
    elif isinstance(r, SetpointRecord):
        assert r.body_rates.shape == r.angular_accel.shape == (3,) and isinstance(r.source, str)
    else:
        assert isinstance(r, EventRecord) and isinstance(r.kind, str) and isinstance(r.detail, dict)


def _not_mcap(data: bytes) -> bool:
    return not MAGIC.startswith(data[:8]) if len(data) < 8 else data[:8] != MAGIC


def read_all(path: Path, data: bytes) -> Counter:
    """Every reading function over ``path`` (holding ``data``): only the not-MCAP
    ValueError, and only for a file that does not start with the magic; bounded time."""
    out = Counter()
    calls = {
        "read": lambda: _read(path, out),
        "replay": lambda: _replay(path, out),
        "inspect": lambda: inspect_recording(path),
        "metadata": lambda: out.update(metadata=len(recording_metadata(path))),
    }
    for name, call in calls.items():
        t0 = time.perf_counter()
        try:
            call()
            assert not _not_mcap(data), f"{name}: read a file without the MCAP magic"
        except ValueError as e:
            assert _not_mcap(data) and str(e).endswith("not an MCAP file"), f"{name}: {e!r}"
            out["not_mcap"] += 1
        assert time.perf_counter() - t0 < TIME_LIMIT_S, name
    return out


def _read(path: Path, out: Counter) -> None:
    reader = read_recording(path)
    for r in reader:
        check_record(r)
        out["records"] += 1
    out.update(bad=reader.bad_records, truncated=reader.truncated, complete=reader.complete)


def _replay(path: Path, out: Counter) -> None:
    est = CheckingEstimator()
    res = replay(path, {"fc": FcDecoder()}, est)
    assert res.bad_records == out["bad"]
    out.update(replayed_estimates=res.estimates, fed=est.added)


def corrupted_case(directory: Path, seed: int, mode: str, compression: str) -> Counter:
    rng = random.Random(seed)
    data = corrupt_file(samples(directory)[compression], rng, mode)
    path = directory / "case.mcap"
    path.write_bytes(data)
    return read_all(path, data) + Counter(cases=1, bytes=len(data))


def random_case(directory: Path, data: bytes, with_magic: bool) -> Counter:
    data = MAGIC + data if with_magic else data
    path = directory / "case.mcap"
    path.write_bytes(data)
    return read_all(path, data) + Counter(cases=1, bytes=len(data))


def crafted_case(directory: Path, seed: int) -> Counter:
    data, expect = crafted_file(random.Random(seed))
    path = directory / "case.mcap"
    path.write_bytes(data)
    got = read_all(path, data)
    assert got["records"] == expect["valid"] and got["bad"] == expect["bad"], (got, expect)
    assert got["metadata"] == expect["metadata"]
    return got + Counter(cases=1, bytes=len(data), expected=expect["valid"] + expect["bad"],
                         counted=got["records"] + got["bad"])


# --- properties --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def directory(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzz_recording")
    samples(d)
    return d


@fast(80)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(CORRUPTIONS), compression=st.sampled_from(COMPRESSIONS))
def test_corrupted_recordings_read_up_to_the_damage(directory, seed, mode, compression):
    corrupted_case(directory, seed, mode, compression)


@fast(100)
@given(data=st.binary(max_size=2000), with_magic=st.booleans())
def test_random_files_are_not_mcap_or_end_as_truncated(directory, data, with_magic):
    random_case(directory, data, with_magic)


@fast(120)
@given(seed=st.integers(0, 2**32 - 1))
def test_malformed_records_are_counted_and_skipped(directory, seed):
    crafted_case(directory, seed)


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(text: bytes) -> bytes:
    return struct.pack("<I", len(text)) + text


@pytest.mark.parametrize("claimed", ["beyond", "small"])
def test_a_chunk_that_would_decompress_beyond_the_bound_ends_the_reading(tmp_path, claimed):
    """A ~60 kB zstd chunk of zeros holding 1.5 x the bound, claiming that size (refused
    before decompressing) or 100 bytes (refused after 101 decompressed bytes): mcap's own
    reader decompresses all of it, whatever the chunk claims."""
    import zstandard

    size = MAX_CHUNK_BYTES + MAX_CHUNK_BYTES // 2
    compressor = zstandard.ZstdCompressor().compressobj()
    zero = bytes(1 << 20)
    compressed = b"".join(compressor.compress(zero) for _ in range(size >> 20)) + compressor.flush()
    declared = size if claimed == "beyond" else 100
    chunk = struct.pack("<QQQI", 0, 0, declared, 0) + _string(b"zstd") + struct.pack("<Q", len(compressed)) + compressed
    path = tmp_path / "bomb.mcap"
    path.write_bytes(MAGIC + _record(0x01, _string(b"") + _string(b"test")) + _record(0x06, chunk))
    t0 = time.perf_counter()
    reader = read_recording(path)
    assert list(reader) == [] and reader.truncated
    assert ("beyond the bound" if claimed == "beyond" else "holds more than 101 bytes, claims 100") in reader.error
    assert time.perf_counter() - t0 < 2.0
