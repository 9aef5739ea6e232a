"""Recording and replay of the service's data flow, as MCAP.

Why MCAP: it is the open, self-describing log container Foxglove maintains (spec and
readers for Python, C++, Go, Rust, TypeScript), opened directly by Foxglove and the ``mcap``
CLI; it is chunked, compressed (zstd/lz4) and indexed, and its records can be read
sequentially, so a file whose writer was killed before the summary stays readable up to
its last complete chunk.

One file per run; records are written in the order the calls were made, which is the
control thread's order (replay depends on it):

============  ===========================================================  ==================
topic         message (JSON, schema encoding ``jsonschema``)                log_time (ns)
============  ===========================================================  ==================
/raw/<link>   ``{t, data}``: arrival time (s) and the bytes (base64);       arrival time
              the MCAP sequence number counts the link's chunks
/estimate     ``{t, p, v, q, omega, gyro_bias, accel_bias,                  t
              covariance_diagonal, covariance}`` (see :class:`RecorderConfig`)
/setpoint     the :class:`~offboard.PilotCommand` fields                    cmd.t
/event        ``{t, kind, detail}``                                         t
============  ===========================================================  ==================

plus a metadata record ``companion``: each key of the caller's dict as a JSON string (the
effective configuration, so replay can rebuild the same estimator) and ``recording``
(format, options, versions, creation time). ``log_time`` is the process clock in integer
ns (clamped at 0), which is what Foxglove's timeline shows.

Encodings, and why:

- Raw bytes are a base64 string marked ``contentEncoding: base64`` inside JSON: Foxglove
  decodes that as a byte array and shows it next to ``t`` (a custom binary message
  encoding would be ~12 % smaller after compression, measured, but Foxglove could not
  open the channel at all). The float ``t`` is in the message because an integer-ns ``log_time``
  cannot carry every double, and the decoders stamp measurements from ``t``: replay needs
  the exact float.
- Floats are JSON numbers: Python writes them with ``repr``, the shortest text that reads
  back to the same double, so they round-trip bit-for-bit. NaN/inf are not JSON (Foxglove
  rejects the message): they are written as null and counted (``non_finite``); the
  estimator never holds them.
- ``covariance_diagonal`` is JSON numbers (Foxglove plots it). The full (15, 15)
  covariance, when configured, is one base64 string of little-endian float64, row-major:
  as 225 JSON numbers it compresses to about the same size but costs ~5x the encoding time
  (measured 240 vs 50 µs per estimate).

Threading: the recording calls only put a tuple on an unbounded queue (~1 µs median; they
never block and never drop). A writer thread encodes, compresses and writes, and every
``flush_interval_s`` finishes the open MCAP chunk and fsyncs, so a killed process or a
power cut loses at most that much. :meth:`Recorder.close` drains the queue and writes the
summary and footer (time proportional to what is queued). If the writer falls behind, the
queue grows: its depth is watched, and above ``queue_high_water`` the health says
``behind`` and a warning is logged; nothing is dropped. A failing disk is counted
(``write_errors``), the health says ``failed``, and what can no longer be written is
counted as ``lost``; nothing is raised into the callers.

Replay lives in :mod:`companion.replay` (the names ``replay``, ``ReplayResult`` and
``add_measurements`` are still importable from here).
"""
from __future__ import annotations

import base64
import io
import json
import logging
import math
import mmap
import os
import platform
import queue
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from importlib import metadata as package_metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.records import Chunk as McapChunk
from mcap.stream_reader import breakup_chunk
from mcap.writer import MCAP0_MAGIC as _MAGIC
from mcap.writer import CompressionType, Writer

from estimator import AttitudeSample, GnssFix, ImuSample, MagSample, NavState
from offboard import PilotCommand

if TYPE_CHECKING:
    from links import Chunk

log = logging.getLogger("companion.recording")

FORMAT_VERSION = 1
METADATA_NAME = "companion"
RAW_PREFIX = "/raw/"
TOPIC_ESTIMATE = "/estimate"
TOPIC_SETPOINT = "/setpoint"
TOPIC_EVENT = "/event"
ESTIMATOR_INPUTS = (ImuSample, GnssFix, MagSample, AttitudeSample)
"""The decoded types that go into ``Estimator.add``, live and in replay (anything else a
decoder yields, e.g. FC status, does not touch the estimator)."""

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_MAX_CHUNK_SIZE = 1 << 28
MAX_CHUNK_BYTES = 2 * _MAX_CHUNK_SIZE
"""Largest decompressed chunk the reader opens (twice the largest ``chunk_size_bytes`` a
recorder takes: a chunk ends after the message that crosses it). A chunk that claims or
holds more ends the reading like damage: a few kB of crafted zstd can hold gigabytes."""
_STATE_FIELDS = ("p", "v", "q", "omega", "gyro_bias", "accel_bias")
_NS_MAX = 2 ** 64 - 1


@dataclass(frozen=True)
class RecorderConfig:
    """How a recording is written.

    ``covariance``: ``diagonal`` (default) writes the error-state variances, ``full`` also the
    whole matrix. A minute of flight (400 Hz MAVLink IMU, 100 Hz estimates and setpoints,
    zstd) takes ~4.3 MB with the diagonal, ~14 MB in full, and full adds little to the
    replay check: p, v, q and the biases are compared exactly, and every update's gain runs
    through the off-diagonal terms, so a divergence anywhere in the matrix shows there at
    the next update; an exact replay also regenerates the full matrix offline.
    ``flush_interval_s`` bounds what a killed process or a power cut loses (with ``fsync``);
    shorter chunks compress a little worse. ``queue_high_water``: queued records beyond
    which the health reports ``behind`` (nothing is dropped).
    """

    compression: str = field(default="zstd", metadata={"choices": tuple(_COMPRESSION)})
    covariance: str = field(default="diagonal", metadata={"choices": ("diagonal", "full")})
    flush_interval_s: float = field(default=1.0, metadata={"range": (0.01, 60.0), "unit": "s"})
    fsync: bool = True
    chunk_size_bytes: int = field(default=1 << 20, metadata={"range": (1024, _MAX_CHUNK_SIZE), "unit": "B"})
    queue_high_water: int = field(default=10000, metadata={"range": (10, 100_000_000)})


# --- JSON schemas (Foxglove reads field names and types from them for its plots) -------

def _array(n: int | None, description: str) -> dict:
    a: dict = {"type": "array", "items": {"type": "number"}, "description": description}
    if n is not None:
        a["minItems"] = a["maxItems"] = n
    return a


_T = {"type": "number", "description": "process clock (s)"}
_SCHEMAS: dict[str, dict] = {
    "agile_companion.RawChunk": {
        "type": "object",
        "description": "Bytes as read from a link (one read), replayable through the link's decoder",
        "properties": {
            "t": {"type": "number", "description": "arrival time, process clock (s)"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "the bytes read"},
        },
        "required": ["t", "data"],
    },
    "agile_companion.Estimate": {
        "type": "object",
        "description": "The estimate the control loop used; non-finite numbers are written as null",
        "properties": {
            "t": _T,
            "p": _array(3, "position, world ENU (m)"),
            "v": _array(3, "velocity, world ENU (m/s)"),
            "q": _array(4, "attitude body FLU -> world ENU, Hamilton [w, x, y, z]"),
            "omega": _array(3, "bias-corrected body rate, FLU (rad/s)"),
            "gyro_bias": _array(3, "gyro bias, body (rad/s)"),
            "accel_bias": _array(3, "accelerometer bias, body (m/s^2)"),
            "covariance_diagonal": _array(None, "error-state variances [dp, dtheta(world), dv, dbg, dba]"),
            "covariance": {"type": "string", "contentEncoding": "base64",
                           "description": "full error-state covariance, little-endian float64, row-major"},
        },
        "required": ["t", "p", "v", "q", "omega", "gyro_bias", "accel_bias"],
    },
    "agile_companion.Setpoint": {
        "type": "object",
        "description": "The setpoint sent to the flight controller",
        "properties": {
            "t": _T,
            "body_rates": _array(3, "body rates, FLU (rad/s)"),
            "thrust_normalized": {"type": "number", "description": "FC normalised thrust [0, 1]"},
            "angular_accel": _array(3, "angular acceleration feed-forward, FLU (rad/s^2)"),
            "thrust": {"type": "number", "description": "collective thrust (N)"},
            "source": {"type": "string", "description": "controller that produced it"},
            "solve_ms": {"type": "number", "description": "solver time (ms)"},
        },
        "required": ["t", "body_rates", "thrust_normalized", "source"],
    },
    "agile_companion.Event": {
        "type": "object",
        "description": "A service event",
        "properties": {"t": _T, "kind": {"type": "string"}, "detail": {"type": "object"}},
        "required": ["t", "kind", "detail"],
    },
}
_RAW_SCHEMA, _ESTIMATE_SCHEMA, _SETPOINT_SCHEMA, _EVENT_SCHEMA = _SCHEMAS


# --- encoding helpers -------------------------------------------------------------------

def _json_default(obj: Any) -> Any:
    """numpy values as plain JSON values (anything else is an encoding error)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _finite(obj: Any) -> tuple[Any, int]:
    """``obj`` with every non-finite float replaced by None, and how many were."""
    if isinstance(obj, float):
        return (obj, 0) if math.isfinite(obj) else (None, 1)
    if isinstance(obj, dict):
        out, n = {}, 0
        for k, v in obj.items():
            out[k], m = _finite(v)
            n += m
        return out, n
    if isinstance(obj, (list, tuple)):
        items = [_finite(v) for v in obj]
        return [v for v, _ in items], sum(m for _, m in items)
    if isinstance(obj, (np.ndarray, np.generic)):
        return _finite(_json_default(obj))
    return obj, 0


def _dumps(obj: Any) -> tuple[bytes, int]:
    """Compact JSON of ``obj`` and the number of non-finite floats written as null."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default).encode(), 0
    except ValueError:  # a NaN/inf somewhere: the rare path walks the object
        clean, n = _finite(obj)
        return json.dumps(clean, separators=(",", ":"), allow_nan=False, default=_json_default).encode(), n


def _ns(t: float) -> int:
    """Process time (s) as MCAP log_time: ns clamped to the unsigned 64-bit range."""
    ns = float(t) * 1e9  # a Python float overflows to inf quietly
    if not math.isfinite(ns):
        return _NS_MAX if ns > 0 else 0
    return min(max(0, round(ns)), _NS_MAX)


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _vec(x) -> list:
    return np.asarray(x, dtype=float).tolist()


def _version(package: str) -> str:
    try:
        return package_metadata.version(package)
    except package_metadata.PackageNotFoundError:
        return "unknown"


_STOP = object()


class Recorder:
    """Writes one MCAP recording; the recording calls never block (see the module docstring).

    ``metadata``: JSON-able values (numpy arrays allowed; NaN is kept as Python's JSON
    ``NaN`` so a configuration round-trips exactly), stored under the ``companion`` record;
    the key ``recording`` is reserved. The file is created and its header and metadata
    written (and fsynced) before the constructor returns: an existing file
    (``FileExistsError``, never overwritten) or an unwritable path raises ``OSError`` here,
    at start-up, and never later.

    ``counters``: ``enqueued`` (calls accepted), ``records`` / ``bytes`` (messages and their
    JSON bytes safely in the file as of the last flush), ``queue_depth_max``,
    ``high_water_events``, ``non_finite``, ``encode_errors`` (objects that could not be
    encoded, skipped), ``write_errors``, ``lost`` (accepted but not in the file: after a
    write error, and the unflushed records it took with it), ``after_close`` (calls after
    :meth:`close`, ignored), ``flushes``, ``file_bytes``.
    """

    def __init__(self, path: str | Path, metadata: Mapping[str, Any], clock: Callable[[], float] = time.monotonic,
                 config: RecorderConfig = RecorderConfig()):
        if "recording" in metadata:
            raise ValueError("metadata key 'recording' is reserved for the recorder")
        self.path = Path(path)
        self.config = config
        self._clock = clock
        self.counters = dict.fromkeys(
            ("enqueued", "records", "bytes", "queue_depth_max", "high_water_events", "non_finite", "encode_errors",
             "write_errors", "lost", "after_close", "flushes", "file_bytes"), 0)
        info = {
            "format": FORMAT_VERSION, "compression": config.compression, "covariance": config.covariance,
            "flush_interval_s": config.flush_interval_s, "clock_start": clock(),
            # The one wall-clock reading: which day/flight this was (the records use the process clock).
            "created_utc": datetime.now(timezone.utc).isoformat(),
            "versions": {"agile-companion": _version("agile-companion"), "mcap": _version("mcap"),
                         "numpy": np.__version__, "python": platform.python_version()},
        }
        entries = {k: json.dumps(v, default=_json_default) for k, v in {**metadata, "recording": info}.items()}
        self._file = open(self.path, "xb")  # never over an earlier flight's recording
        try:
            self._writer = Writer(self._file, chunk_size=config.chunk_size_bytes,
                                  compression=_COMPRESSION[config.compression])
            self._writer.start(library=f"agile-companion/{info['versions']['agile-companion']}")
            self._writer.add_metadata(METADATA_NAME, entries)
            self._schema_ids = {name: self._writer.register_schema(name, "jsonschema", json.dumps(s).encode())
                                for name, s in _SCHEMAS.items()}
            self._channels = {topic: self._register(topic, schema) for topic, schema in (
                (TOPIC_ESTIMATE, _ESTIMATE_SCHEMA), (TOPIC_SETPOINT, _SETPOINT_SCHEMA), (TOPIC_EVENT, _EVENT_SCHEMA))}
            self._file.flush()
            if config.fsync:
                os.fsync(self._file.fileno())
        except BaseException:
            self._file.close()
            raise
        self._sequence: dict[int, int] = {}
        self._pending_records = self._pending_bytes = 0
        self._failed = self._behind = self._closed = False
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # --- the recording calls (any thread; never block, never raise) ----------------------

    def chunk(self, chunk: Chunk) -> None:
        """A link's raw chunk (its ``measurements`` are not recorded: replay re-decodes)."""
        self._put((self._write_raw, chunk))

    def estimate(self, t: float, state: NavState) -> None:
        """The estimate used at control time ``t`` (``estimator.state_at(t)``). It is encoded
        later: the caller must not modify it afterwards."""
        self._put((self._write_estimate, t, state))

    def setpoint(self, cmd: PilotCommand) -> None:
        """The setpoint sent to the FC."""
        self._put((self._write_setpoint, cmd))

    def event(self, t: float, kind: str, detail: Mapping[str, Any] | None = None) -> None:
        """A service event with JSON-able details (numpy values allowed)."""
        self._put((self._write_event, t, kind, detail or {}))

    def _put(self, item: tuple) -> None:
        with self._lock:  # so nothing slips in behind close()'s stop marker
            if self._closed:
                self.counters["after_close"] += 1
                return
            self.counters["enqueued"] += 1
            self._queue.put(item)

    # --- lifecycle ------------------------------------------------------------------------

    def close(self, timeout: float | None = None) -> bool:
        """Write everything queued, then the summary and footer, and close the file.
        Idempotent; True once finished (False: still writing after ``timeout`` s — the file
        is then readable up to its last flush)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._queue.put((_STOP,))
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def health(self) -> dict:
        """``state``: ``ok`` | ``behind`` (queue above the high-water mark) | ``failed``
        (disk error) | ``closed``; the current ``queue_depth`` and the counters."""
        if self._failed:
            state = "failed"
        elif self._closed and not self._thread.is_alive():
            state = "closed"
        else:
            state = "behind" if self._behind else "ok"
        return {"state": state, "path": str(self.path), "queue_depth": self._queue.qsize(), **self.counters}

    # --- writer thread --------------------------------------------------------------------

    def _run(self) -> None:
        interval = self.config.flush_interval_s
        last_flush = self._clock()
        while True:
            self._watch_depth(self._queue.qsize())
            try:
                item = self._queue.get(timeout=interval)
            except queue.Empty:
                if self._pending_records:
                    self._flush()
                    last_flush = self._clock()
                continue
            if item[0] is _STOP:
                break
            self._write(item)
            now = self._clock()
            if now - last_flush >= interval:
                self._flush()
                last_flush = now
        self._finish()

    def _watch_depth(self, depth: int) -> None:
        c = self.counters
        if depth > c["queue_depth_max"]:
            c["queue_depth_max"] = depth
        high = self.config.queue_high_water
        if not self._behind and depth >= high:
            self._behind = True
            c["high_water_events"] += 1
            log.warning("recorder %s is behind: %d records queued (high-water mark %d)", self.path, depth, high)
        elif self._behind and depth <= high // 2:
            self._behind = False
            log.info("recorder %s caught up (%d queued)", self.path, depth)

    def _write(self, item: tuple) -> None:
        write, *args = item
        if self._failed:
            self.counters["lost"] += 1
            return
        try:
            channel, log_time, payload = write(*args)
        except Exception as e:  # a caller's object that cannot be encoded: counted, never fatal
            self.counters["encode_errors"] += 1
            if self.counters["encode_errors"] == 1:
                log.error("recorder: cannot encode a record (%s); such records are skipped and counted", e)
            return
        seq = self._sequence.get(channel, 0)
        self._sequence[channel] = (seq + 1) & 0xFFFFFFFF
        try:
            self._writer.add_message(channel, log_time, payload, log_time, seq)
        except Exception as e:  # the disk (or the writer) failed: the file is not trusted past here
            self._pending_records += 1
            self._fail(e)
            return
        self._pending_records += 1
        self._pending_bytes += len(payload)

    def _encode(self, obj: Any) -> bytes:
        payload, n = _dumps(obj)
        self.counters["non_finite"] += n
        return payload

    def _register(self, topic: str, schema: str) -> int:
        return self._writer.register_channel(topic, "json", self._schema_ids[schema])

    def _write_raw(self, chunk: Chunk) -> tuple[int, int, bytes]:
        topic = RAW_PREFIX + chunk.link
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._register(topic, _RAW_SCHEMA)
        return channel, _ns(chunk.t), self._encode({"t": chunk.t, "data": _b64(chunk.data)})

    def _write_estimate(self, t: float, s: NavState) -> tuple[int, int, bytes]:
        msg = {"t": t, **{name: _vec(getattr(s, name)) for name in _STATE_FIELDS}}
        if s.covariance is not None:
            P = np.asarray(s.covariance, dtype=float)
            msg["covariance_diagonal"] = np.diagonal(P).tolist()
            if self.config.covariance == "full":
                msg["covariance"] = _b64(np.ascontiguousarray(P, dtype="<f8").tobytes())
        return self._channels[TOPIC_ESTIMATE], _ns(t), self._encode(msg)

    def _write_setpoint(self, cmd: PilotCommand) -> tuple[int, int, bytes]:
        msg = {"t": cmd.t, "body_rates": _vec(cmd.body_rates), "thrust_normalized": float(cmd.thrust_normalized),
               "angular_accel": _vec(cmd.angular_accel), "thrust": float(cmd.thrust), "source": str(cmd.source),
               "solve_ms": float(cmd.solve_ms)}
        return self._channels[TOPIC_SETPOINT], _ns(cmd.t), self._encode(msg)

    def _write_event(self, t: float, kind: str, detail: Mapping[str, Any]) -> tuple[int, int, bytes]:
        return self._channels[TOPIC_EVENT], _ns(t), self._encode({"t": t, "kind": str(kind), "detail": dict(detail)})

    def _flush(self) -> None:
        """Finish the open chunk and hand it to the disk (the loss bound on a kill)."""
        if self._failed:
            return
        try:
            self._writer.flush()
            if self.config.fsync:
                os.fsync(self._file.fileno())
        except Exception as e:  # OSError from the disk above all; the thread must survive any
            self._fail(e)
            return
        self._commit()

    def _commit(self) -> None:
        c = self.counters
        c["records"] += self._pending_records
        c["bytes"] += self._pending_bytes
        c["flushes"] += 1
        c["file_bytes"] = self._file.tell()
        self._pending_records = self._pending_bytes = 0

    def _fail(self, e: Exception) -> None:
        self.counters["write_errors"] += 1
        self.counters["lost"] += self._pending_records
        self._pending_records = self._pending_bytes = 0
        self._failed = True
        log.error("recorder %s: write failed (%s); recording stopped, further records are counted as lost",
                  self.path, e)

    def _finish(self) -> None:
        try:
            if not self._failed:
                try:
                    self._writer.finish()
                    self._file.flush()
                    if self.config.fsync:
                        os.fsync(self._file.fileno())
                except Exception as e:
                    self._fail(e)
                else:
                    self._commit()
        finally:
            try:
                self._file.close()
            except Exception as e:  # the buffered tail could not be written
                if not self._failed:
                    self._fail(e)


# --- reading ------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class RawRecord:
    """A recorded chunk: ``link``, arrival time ``t`` (s), the bytes, the link's chunk number."""

    link: str
    t: float
    data: bytes
    seq: int


@dataclass(frozen=True, slots=True)
class EstimateRecord:
    """A recorded estimate at control time ``t``, with :class:`~estimator.NavState`'s field
    names and shapes; ``covariance`` (15, 15) only when recorded in full, else None."""

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    covariance_diagonal: np.ndarray | None
    covariance: np.ndarray | None


SetpointRecord = PilotCommand
"""A recorded setpoint is the :class:`~offboard.PilotCommand` that was sent."""


@dataclass(frozen=True, slots=True)
class EventRecord:
    t: float
    kind: str
    detail: dict


Record = RawRecord | EstimateRecord | SetpointRecord | EventRecord


_JSON_NUMBERS = (int, float, type(None))  # null: how a NaN is written


def _field(d: dict, name: str):
    try:
        return d[name]
    except KeyError:
        raise ValueError(f"no {name!r}") from None


def _float(d: dict, name: str) -> float:
    """A number (null: NaN) field as a float."""
    x = _field(d, name)
    if type(x) not in _JSON_NUMBERS:
        raise ValueError(f"{name!r} is not a number")
    try:
        return math.nan if x is None else float(x)
    except OverflowError:  # a JSON integer beyond any float
        raise ValueError(f"{name!r} is out of range") from None


def _time(d: dict) -> float:
    t = _float(d, "t")
    if not math.isfinite(t):
        raise ValueError("'t' is not finite")
    return t


def _vector(d: dict, name: str, n: int | None = None) -> np.ndarray:
    """A list of numbers (null: NaN) field, of ``n`` of them if given, as a float array."""
    x = _field(d, name)
    if type(x) is not list or (n is not None and len(x) != n) or not all(type(v) in _JSON_NUMBERS for v in x):
        raise ValueError(f"{name!r} is not a list of {n or 'some'} numbers")
    try:
        return np.array(x, dtype=float)
    except OverflowError:
        raise ValueError(f"{name!r} is out of range") from None


def _text(d: dict, name: str, kind: type = str):
    x = _field(d, name)
    if type(x) is not kind:
        raise ValueError(f"{name!r} is not a {kind.__name__}")
    return x


def _base64_field(d: dict, name: str) -> bytes:
    return base64.b64decode(_text(d, name), validate=True)  # binascii.Error is a ValueError


def _decode(topic: str | None, message: Message) -> Record | None:
    """The record a message holds; None for a topic this version does not know; ValueError
    (or RecursionError, for JSON nested beyond the parser) for anything malformed."""
    if topic is None:
        raise ValueError(f"message on channel {message.channel_id}, which was never announced")
    if not (topic.startswith(RAW_PREFIX) or topic in (TOPIC_ESTIMATE, TOPIC_SETPOINT, TOPIC_EVENT)):
        return None
    d = json.loads(message.data)
    if type(d) is not dict:
        raise ValueError("not a JSON object")
    t = _time(d)
    if topic.startswith(RAW_PREFIX):
        return RawRecord(topic[len(RAW_PREFIX):], t, _base64_field(d, "data"), message.sequence)
    if topic == TOPIC_ESTIMATE:
        P = None
        if d.get("covariance") is not None:
            raw = _base64_field(d, "covariance")
            n = math.isqrt(len(raw) // 8)
            if n == 0 or n * n * 8 != len(raw):
                raise ValueError("'covariance' is not a square float64 matrix")
            P = np.frombuffer(raw, dtype="<f8").astype(float).reshape(n, n)
        diag = None if d.get("covariance_diagonal") is None else _vector(d, "covariance_diagonal")
        return EstimateRecord(t, **{name: _vector(d, name, 4 if name == "q" else 3) for name in _STATE_FIELDS},
                              covariance_diagonal=diag, covariance=P)
    if topic == TOPIC_SETPOINT:
        return SetpointRecord(t, _vector(d, "body_rates", 3), _float(d, "thrust_normalized"),
                              _vector(d, "angular_accel", 3), _float(d, "thrust"), _text(d, "source"),
                              _float(d, "solve_ms"))
    return EventRecord(t, _text(d, "kind"), _text(d, "detail", dict))


def _check_magic(f, path: Path) -> bool:
    """False for a file that is a proper prefix of the MCAP magic (empty, or cut within
    it: a truncated recording); raises ValueError for one that does not start with it."""
    head = f.read(len(_MAGIC))
    f.seek(0)
    if head != _MAGIC[:len(head)]:
        raise ValueError(f"{path}: not an MCAP file")
    return len(head) == len(_MAGIC)


def _chunk_records(chunk: McapChunk) -> list:
    """The records in a chunk, decompressed within :data:`MAX_CHUNK_BYTES` and checked
    against its size and CRC; ValueError for one that is beyond the bound or not what it
    claims (mcap's own reader decompresses whatever a zstd frame or lz4 holds)."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"chunk of {size} bytes is beyond the bound of {MAX_CHUNK_BYTES}")
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True).read(size + 1)
    elif chunk.compression == "lz4":
        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"chunk compression {chunk.compression!r} is not supported")
    if len(data) != size:
        raise ValueError(f"chunk holds {'more than ' if len(data) > size else ''}{len(data)} bytes, claims {size}")
    return breakup_chunk(replace(chunk, compression="", data=data), validate_crc=True)


# MCAP records (spec: opcode u8, content length u64 LE, content). The top-level records the
# reader needs, and those it passes over (indexes and statistics: it reads in file order).
_RECORD_HEAD = 9
_TOP_LEVEL = {Opcode.HEADER: Header, Opcode.CHANNEL: Channel, Opcode.SCHEMA: Schema, Opcode.METADATA: Metadata,
              Opcode.CHUNK: McapChunk, Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer}
_PASSED_OVER = {Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX,
                Opcode.STATISTICS, Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET}
# DataEnd ends the data section: opcode, length 4 (then its CRC). Nine bytes a resync can
# look for (a chunk is recognised by decoding it).
_DATA_END_HEAD = bytes([Opcode.DATA_END]) + (4).to_bytes(8, "little")


@dataclass
class _Damage:
    """Bytes ``start``..``end`` of the file that could not be read; ``chunk``: they held a
    chunk (or what is left of one)."""

    start: int
    end: int
    chunk: bool
    reason: str


def _parse(opcode: int, content: bytes):
    """The record of ``opcode`` from its content; ValueError when the content is not exactly one."""
    stream = ReadDataStream(io.BytesIO(content))
    try:
        record = Message.read(stream, len(content)) if opcode == Opcode.MESSAGE else _TOP_LEVEL[opcode].read(stream)
    except (EndOfFile, struct.error, UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"malformed {Opcode(opcode).name.lower()} record: {type(e).__name__}") from None
    if stream.count != len(content):
        raise ValueError(f"{Opcode(opcode).name.lower()} record of {len(content)} bytes holds {stream.count}")
    return record


class _McapScan:
    """The top-level records of an MCAP file in file order, past damage.

    Yields mcap records (a chunk as the records it holds, CRC checked) and a
    :class:`_Damage` for each stretch that cannot be read: a record whose framing, content
    or CRC is wrong. After damage the scan resynchronises on the next offset where a chunk
    decodes with a valid CRC, or where the data section ends; a stretch after which nothing
    readable follows is the file's (cut) end: ``end`` says why it stopped. Memory: the file
    is mapped, one chunk is decoded at a time."""

    def __init__(self, buf: mmap.mmap | bytes):
        self.buf, self.size = buf, len(buf)
        self.end: str | None = None  # why the scan stopped before the footer, None after it

    def _record_at(self, pos: int) -> tuple[int, int, bytes] | None:
        """(opcode, end, content) of a record whose framing fits the file, else None."""
        if pos + _RECORD_HEAD > self.size:
            return None
        opcode = self.buf[pos]
        end = pos + _RECORD_HEAD + int.from_bytes(self.buf[pos + 1:pos + _RECORD_HEAD], "little")
        if end > self.size:
            return None
        return opcode, end, self.buf[pos + _RECORD_HEAD:end]

    def _chunk_at(self, pos: int) -> tuple[int, list] | None:
        """(end, records) of a chunk at ``pos`` that decodes and passes its CRC, else None.
        The cheap checks first, on the bytes in place: a resync tries every 0x06 byte of a
        damaged stretch. Content: 3 u64 times/size, u32 CRC, then the compression's u32 length."""
        head = pos + _RECORD_HEAD
        length = int.from_bytes(self.buf[pos + 1:head], "little")
        if self.buf[pos] != Opcode.CHUNK or length < 40 or head + length > self.size or int.from_bytes(self.buf[head + 28:head + 32], "little") > 4:
            return None
        opcode, end, content = self._record_at(pos)
        try:
            return end, _chunk_records(_parse(opcode, content))
        except Exception:  # noqa: BLE001 - whatever a damaged chunk makes the decoders raise
            return None

    def _resync(self, start: int) -> tuple[int, list | None] | None:
        """The first offset after ``start`` where reading can go on: (offset, records of
        the chunk there) or (offset, None) at the data section's end; None if nothing follows."""
        pos = start
        stop = self.buf.find(_DATA_END_HEAD, start + 1)
        while True:
            pos = self.buf.find(bytes([Opcode.CHUNK]), pos + 1)
            if stop != -1 and (pos == -1 or stop < pos):
                return stop, None
            if pos == -1:
                return None
            chunk = self._chunk_at(pos)
            if chunk is not None:
                return pos, chunk[1]

    def summary_channels(self) -> list[Channel]:
        """The channels the summary section repeats (a complete file's), so messages whose
        channel was announced in a damaged chunk still get their topic; [] without one."""
        at = self.size - len(_MAGIC) - _RECORD_HEAD - 20  # the footer: 3 fields, 20 bytes
        found = self._record_at(at) if at >= len(_MAGIC) else None
        if found is None or found[0] != Opcode.FOOTER or found[1] != self.size - len(_MAGIC):
            return []
        try:
            pos = _parse(Opcode.FOOTER, found[2]).summary_start
        except ValueError:
            return []
        channels = []
        while 0 < pos < at and (found := self._record_at(pos)) is not None:
            if found[0] == Opcode.CHANNEL:
                try:
                    channels.append(_parse(Opcode.CHANNEL, found[2]))
                except ValueError:
                    pass  # that one only; the next record's framing is still known
            pos = found[1]
        return channels

    def records(self, metadata_only: bool = False) -> Iterator:
        """The records (see the class); ``metadata_only``: stop at the first chunk (the
        recorder writes its metadata before any)."""
        pos = len(_MAGIC)
        while pos < self.size:
            found = self._record_at(pos)
            reason = None
            if found is None:
                reason = "record framing runs past the end of the file"
            elif found[0] not in _TOP_LEVEL and found[0] not in _PASSED_OVER and found[0] != Opcode.MESSAGE:
                reason = f"unknown record opcode 0x{found[0]:02x}"
            else:
                opcode, end, content = found
                if opcode in _PASSED_OVER:
                    pos = end
                    continue
                if metadata_only and opcode == Opcode.CHUNK:
                    return
                try:
                    record = _parse(opcode, content)
                    inner = _chunk_records(record) if opcode == Opcode.CHUNK else None
                except Exception as e:  # noqa: BLE001 - a damaged record, whatever the decoders raise
                    reason = str(e) or type(e).__name__
                else:
                    if isinstance(record, Footer):
                        if self.buf[end:end + len(_MAGIC)] != _MAGIC:
                            self.end = "invalid closing magic"
                        return
                    yield from (record,) if inner is None else inner
                    pos = end
                    continue
            resync = self._resync(pos)
            is_chunk = self.buf[pos] == Opcode.CHUNK
            if resync is None:
                self.end = f"{reason} at byte {pos}" if found is not None else f"ends inside a record at byte {pos}"
                if found is not None:  # a whole record there, unreadable, and nothing after it
                    yield _Damage(pos, self.size, is_chunk, reason)
                return
            resume, inner = resync
            yield _Damage(pos, resume, is_chunk, reason)
            if inner is not None:
                yield from inner
                resume = self._record_at(resume)[1]
            pos = resume
        self.end = "ends before the footer"


def _topic(record: Record) -> str:
    if isinstance(record, RawRecord):
        return RAW_PREFIX + record.link
    return {EstimateRecord: TOPIC_ESTIMATE, SetpointRecord: TOPIC_SETPOINT, EventRecord: TOPIC_EVENT}[type(record)]


class RecordingReader:
    """Iterator over a recording's records in file order (see :func:`read_recording`).

    After the iteration: ``complete`` (the footer was reached), ``truncated`` (the file ends
    before it, e.g. the writer was killed) with ``error`` saying what stopped the reading,
    ``records`` read, ``bad_records``: messages that were malformed (not JSON, a field
    missing or of the wrong type or shape, a time that is not finite, on a channel never
    announced), counted and skipped. Damage (a bit flipped, bytes overwritten) costs only
    the chunk it is in: the reading resynchronises on the next chunk that decodes with a
    valid CRC; ``corrupt_chunks`` counts the stretches skipped (each from a damaged record
    to the next readable chunk: one chunk and its index, normally), ``corrupt_bytes`` their
    size, and ``error`` names the first. A file that does not start with the MCAP magic
    raises ``ValueError`` (one that is a prefix of it reads as truncated, empty); nothing
    else is raised.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.complete = self.truncated = False
        self.error: str | None = None
        self.records = self.bad_records = 0
        self.corrupt_chunks = self.corrupt_bytes = 0
        self._records = self._read()

    def __iter__(self) -> RecordingReader:
        return self

    def __next__(self) -> Record:
        return next(self._records)

    def _read(self) -> Iterator[Record]:
        with self.path.open("rb") as f:
            if not _check_magic(f, self.path):
                self.truncated, self.error = True, "ends inside the MCAP magic"
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                yield from self._scan(_McapScan(buf))

    def _scan(self, scan: _McapScan) -> Iterator[Record]:
        topics = {c.id: c.topic for c in scan.summary_channels()}
        for record in scan.records():
            if isinstance(record, _Damage):
                self.corrupt_chunks += 1
                self.corrupt_bytes += record.end - record.start
                self.error = self.error or f"bytes {record.start}-{record.end} skipped: {record.reason}"
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                try:
                    decoded = _decode(topics.get(record.channel_id), record)
                except (ValueError, RecursionError):
                    self.bad_records += 1
                    continue
                if decoded is not None:
                    self.records += 1
                    yield decoded
        self.complete = scan.end is None
        self.truncated = not self.complete
        if scan.end is not None and (self.error is None or not self.corrupt_chunks):
            self.error = scan.end
        elif scan.end is not None and scan.end not in self.error:
            self.error = f"{self.error}; {scan.end}"


def read_recording(path: str | Path) -> RecordingReader:
    """The records of a recording in file order (= the order they were recorded), as far as
    the file is readable; check ``truncated`` and ``corrupt_chunks`` on the returned reader
    afterwards."""
    return RecordingReader(path)


def recording_metadata(path: str | Path) -> dict:
    """The ``companion`` metadata (each key decoded from JSON; a value that is not JSON is
    left out), ``{}`` if the file has none readable. It is written right after the header, so
    truncated files have it. ValueError for a file that is not MCAP."""
    with Path(path).open("rb") as f:
        if not _check_magic(f, Path(path)):
            return {}
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            for record in _McapScan(buf).records(metadata_only=True):
                if isinstance(record, Metadata) and record.name == METADATA_NAME:
                    return dict(_json_entries(record.metadata))
    return {}


def _json_entries(entries: Mapping[str, str]) -> Iterator[tuple[str, Any]]:
    """The entries whose values are JSON, decoded; the others skipped."""
    for k, v in entries.items():
        try:
            yield k, json.loads(v)
        except (ValueError, RecursionError):
            continue


TIMELINE_MAX = 500
"""Events ``inspect_recording`` lists (a flight has tens; a flapping link could have many)."""


def inspect_recording(path: str | Path) -> dict:
    """Summary of a recording for ``companion inspect``: ``duration_s`` (first to last
    record time), ``records`` per topic, ``links`` (chunks and bytes per link),
    ``estimates``, ``setpoints`` / ``setpoint_sources``, ``events``
    by kind, ``timeline``: the first :data:`TIMELINE_MAX` events in order (``t``, ``kind``,
    ``detail``: the phase changes with their reasons, failsafes, link drops),
    ``truncated`` / ``complete`` / ``error``, ``bad_records``, ``corrupt_chunks`` /
    ``corrupt_bytes`` (damage skipped), ``file_bytes``, ``metadata_keys``."""
    path = Path(path)
    topics, links_chunks, links_bytes, sources, events = Counter(), Counter(), Counter(), Counter(), Counter()
    timeline: list[dict] = []
    t0, t1 = math.inf, -math.inf
    reader = read_recording(path)
    for r in reader:
        topics[_topic(r)] += 1
        t0, t1 = min(t0, r.t), max(t1, r.t)
        if isinstance(r, RawRecord):
            links_chunks[r.link] += 1
            links_bytes[r.link] += len(r.data)
        elif isinstance(r, SetpointRecord):
            sources[r.source] += 1
        elif isinstance(r, EventRecord):
            events[r.kind] += 1
            if len(timeline) < TIMELINE_MAX:
                timeline.append({"t": r.t, "kind": r.kind, "detail": r.detail})
    return {
        "path": str(path), "file_bytes": path.stat().st_size, "complete": reader.complete,
        "truncated": reader.truncated, "error": reader.error, "bad_records": reader.bad_records,
        "corrupt_chunks": reader.corrupt_chunks, "corrupt_bytes": reader.corrupt_bytes,
        "duration_s": t1 - t0 if reader.records else 0.0, "t_start": t0 if reader.records else None,
        "t_end": t1 if reader.records else None, "records": dict(topics),
        "links": {k: {"chunks": links_chunks[k], "bytes": links_bytes[k]} for k in sorted(links_chunks)},
        "estimates": topics[TOPIC_ESTIMATE],
        "setpoints": topics[TOPIC_SETPOINT], "setpoint_sources": dict(sources), "events": dict(events),
        "timeline": timeline,
        "metadata_keys": sorted(recording_metadata(path)),
    }

