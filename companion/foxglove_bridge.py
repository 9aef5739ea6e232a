"""Zenoh telemetry in, a Foxglove WebSocket out (``companion ground --foxglove [HOST:]PORT``).

The vehicle's radio link carries Zenoh only; this bridge runs in the ground process. Zenoh
callbacks hand each decoded payload to ``FoxgloveBridge.submit``, which only appends to a
bounded deque (a full queue drops its oldest entry, counted): a slow or stuck viewer can
never stall Zenoh. A worker thread drains the deque, converts and logs to foxglove-sdk,
whose server keeps a bounded backlog per client (``client_backlog``; the SDK drops a slow
client's oldest data there).

Per vehicle ``<key>`` (``agile/<vehicle_id>``), standard Foxglove schemas:

| topic | schema | from |
|---|---|---|
| ``/<key>/pose`` | ``foxglove.PoseInFrame`` (frame ``world``, ENU) | ``state`` p, q |
| ``/tf`` | ``foxglove.FrameTransform`` world → ``<key>/base_link`` (FLU) | ``state`` |
| ``/<key>/scene`` | ``foxglove.SceneUpdate``: ``vehicle`` body, ``covariance`` ellipsoid (position block, ``sigma_scale`` σ), ``trail`` (positions seen, at ``trail_hz``), ``reference`` / ``horizon`` line strips when the state carries them | ``state`` |
| ``/<key>/events`` | ``foxglove.Log`` | ``events`` |
| ``/<key>/state``, ``/setpoint``, ``/health``, ``/estimator``, ``/timing`` | JSON (the payload as sent) | the topic |

The vehicle does not publish its reference path or MPC horizon yet; a ``state`` payload
with ``reference`` / ``horizon`` lists of [x, y, z] ENU points is drawn as soon as it does.
Message times are the ground's wall-clock arrival times (the vehicle's ``t`` is its own
process clock; it stays in the JSON channels). foxglove-sdk is imported here only, so
``companion run`` never needs it.
"""
from __future__ import annotations

import collections
import statistics
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator import quaternion
from links.base import Clock
from links.telemetry import encode

JSON_TOPICS = ("state", "setpoint", "health", "estimator", "timing")
CHANNELS = ("pose", "scene", "events") + JSON_TOPICS
"""Each vehicle's channels, ``topic(vehicle, name)``; plus the shared ``/tf``."""
WORLD_FRAME = "world"
_WARNING_KINDS = ("failsafe", "abort", "fault", "error", "lost", "timeout")


@dataclass(frozen=True)
class FoxgloveConfig:
    """Where the bridge serves, how much it buffers, what it draws."""

    host: str = "127.0.0.1"
    port: int = field(default=8765, metadata={"range": (0, 65535)})
    """0: any free port (``FoxgloveBridge.port`` tells which)."""
    queue_size: int = field(default=1024, metadata={"range": (1, 1_000_000)})
    client_backlog: int = field(default=256, metadata={"range": (1, 1_000_000)})
    period_s: float = field(default=0.005, metadata={"range": (0.0005, 0.5), "unit": "s"})
    """The worker drains the queue this often (polling: Zenoh threads never wake it)."""
    trail_points: int = field(default=600, metadata={"range": (2, 100_000)})
    trail_step_m: float = field(default=0.05, metadata={"range": (0.0, 100.0), "unit": "m"})
    """A position joins the trail once it is this far from the trail's last point."""
    trail_hz: float = field(default=2.0, metadata={"range": (0.1, 100.0), "unit": "Hz"})
    sigma_scale: float = field(default=2.0, metadata={"range": (0.1, 10.0)})
    """The covariance ellipsoid's half-axes in standard deviations."""
    cost_window: int = field(default=2000, metadata={"range": (10, 1_000_000)})


def parse_endpoint(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port), ``default_host`` when none is given; ``ValueError``
    with the reason otherwise."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or default_host
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"{text!r}: expected [HOST:]PORT with a numeric port") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"{text!r}: expected [HOST:]PORT, port 0..65535")
    return host, number


def topic(vehicle: str, name: str) -> str:
    """The Foxglove topic of one of a vehicle's ``CHANNELS`` (``config/foxglove/layout.json``
    names those of ``agile/agile1``)."""
    return f"/{vehicle}/{name}"


def body_frame(vehicle: str) -> str:
    return f"{vehicle}/base_link"


def position_block(state: dict) -> np.ndarray | None:
    """The (3, 3) position covariance of a state payload: from ``covariance_diag`` or a
    diagonal / full ``covariance`` (error-state order starts with δp); None if absent or
    malformed."""
    for key in ("covariance_diag", "covariance"):
        raw = state.get(key)
        if raw is None:
            continue
        try:
            c = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            return None
        if c.ndim == 1 and c.size >= 3:
            return np.diag(c[:3])
        if c.ndim == 2 and c.shape[0] == c.shape[1] and c.shape[0] >= 3:
            return c[:3, :3]
        return None
    return None


def ellipsoid(cov: np.ndarray, sigma_scale: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Diameters along the principal axes and the [w, x, y, z] rotation of those axes for a
    (3, 3) covariance; None when it is not finite."""
    if not np.all(np.isfinite(cov)):
        return None
    diag = np.diag(cov)
    if np.array_equal(cov, np.diag(diag)):  # what the service sends: no decomposition needed
        return 2.0 * sigma_scale * np.sqrt(np.clip(diag, 0.0, None)), np.array([1.0, 0.0, 0.0, 0.0])
    eigval, eigvec = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(eigvec) < 0:
        eigvec[:, 0] = -eigvec[:, 0]  # a rotation, not a reflection
    return 2.0 * sigma_scale * np.sqrt(np.clip(eigval, 0.0, None)), quaternion.from_matrix(eigvec)


def _vec3(x: Any) -> np.ndarray | None:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (3,) and np.all(np.isfinite(a)) else None


def _quat(x: Any) -> np.ndarray | None:
    try:
        q = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    n = np.linalg.norm(q) if q.shape == (4,) else 0.0
    return q / n if np.isfinite(n) and n > 0.0 else None


def _points(x: Any) -> np.ndarray | None:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == 2 and a.shape[1] == 3 and len(a) >= 2 and np.all(np.isfinite(a)) else None


def event_level(kind: str) -> str:
    """``Warning`` for failsafes, aborts, faults and losses, ``Info`` otherwise."""
    return "Warning" if any(w in kind.lower() for w in _WARNING_KINDS) else "Info"


@dataclass
class Trail:
    """The positions a vehicle was seen at (``foxglove.Point3``), and when it was last sent."""

    points: collections.deque
    last: np.ndarray | None = None
    sent: float = -np.inf


class FoxgloveBridge:
    """Telemetry payloads in (``submit``, any thread, never blocks), Foxglove out."""

    def __init__(self, config: FoxgloveConfig, wall: Clock = time.time) -> None:
        self.config = config
        self._wall = wall
        self._queue: collections.deque[tuple[float, str, str, dict]] = collections.deque(maxlen=config.queue_size)
        self._submit_lock = threading.Lock()
        self._submitted = 0
        self._dropped = 0
        self._lock = threading.Lock()
        self._counts = {"published": 0, "bad": 0, "errors": 0}
        self._cost_ns: collections.deque[int] = collections.deque(maxlen=config.cost_window)
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._port = 0
        self._fg: Any = None
        self._channels: dict[tuple[str, str], Any] = {}
        self._trails: dict[str, Trail] = {}
        self.error: str | None = None

    # -- any thread (Zenoh callbacks) ------------------------------------------------------

    def submit(self, vehicle: str, topic: str, payload: dict) -> None:
        """Queue one decoded telemetry payload; returns at once (oldest dropped when full)."""
        item = (self._wall(), vehicle, topic, payload)
        # Zenoh calls back from several threads: the lock (held for a few instructions, never
        # by the worker while it converts) keeps the counts exact.
        with self._submit_lock:
            if len(self._queue) == self._queue.maxlen:
                self._dropped += 1
            self._queue.append(item)
            self._submitted += 1

    # -- lifecycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Start the WebSocket server and the worker; raises ``RuntimeError`` when
        foxglove-sdk is missing and ``OSError``-like errors when the port cannot be bound."""
        try:
            import foxglove
            import foxglove.channels
            import foxglove.messages
        except ImportError:
            raise RuntimeError("--foxglove needs foxglove-sdk: pip install 'agile-companion[ground]'") from None
        self._fg = foxglove
        self._context = foxglove.Context()
        self._server = foxglove.start_server(
            name="agile-companion ground", host=self.config.host, port=self.config.port,
            context=self._context, message_backlog_size=self.config.client_backlog)
        self._port = self._server.port
        self._tf = foxglove.channels.FrameTransformChannel("/tf", context=self._context)
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name="foxglove", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The bound port (the one chosen when configured as 0); kept after ``stop``."""
        return self._port

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def health(self) -> dict:
        """``submitted``, ``dropped`` (queue full), ``published``, ``bad`` (payloads that do not
        fit their topic), ``errors`` (SDK failures), ``queued``, ``publish_cpu_us_median`` (the
        worker's CPU time to convert and log one payload, over the last ``cost_window``: wall
        time on a loaded machine would measure the other processes)."""
        with self._lock:
            out = dict(self._counts)
            cost = list(self._cost_ns)
        return {**out, "submitted": self._submitted, "dropped": self._dropped, "queued": len(self._queue),
                "publish_cpu_us_median": statistics.median(cost) / 1e3 if cost else None, "error": self.error}

    # -- worker ----------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stopping.wait(self.config.period_s):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        while True:
            try:
                rx, vehicle, topic, payload = self._queue.popleft()
            except IndexError:
                return
            t0 = time.thread_time_ns()
            try:
                ok = self._publish(rx, vehicle, topic, payload)
            except Exception as e:  # an SDK failure costs this message, never the worker
                self.error = f"{vehicle}/{topic}: {type(e).__name__}: {e}"
                key = "errors"
            else:
                key = "published" if ok else "bad"
            cost = time.thread_time_ns() - t0
            with self._lock:
                self._counts[key] += 1
                self._cost_ns.append(cost)

    def _channel(self, vehicle: str, name: str) -> Any:
        ch = self._channels.get((vehicle, name))
        if ch is None:
            fc = self._fg.channels
            make = {"pose": fc.PoseInFrameChannel, "scene": fc.SceneUpdateChannel, "events": fc.LogChannel}.get(name)
            ch = (make(topic(vehicle, name), context=self._context) if make is not None
                  else self._fg.Channel(topic(vehicle, name), message_encoding="json", context=self._context))
            self._channels[(vehicle, name)] = ch
        return ch

    def _publish(self, rx: float, vehicle: str, topic: str, payload: dict) -> bool:
        ns = int(rx * 1e9)
        if topic in JSON_TOPICS and (ch := self._channel(vehicle, topic)).has_sinks():
            ch.log(encode(payload), log_time=ns)
        if topic == "state":
            return self._state(rx, ns, vehicle, payload)
        if topic == "events":
            return self._event(rx, ns, vehicle, payload)
        return topic in JSON_TOPICS

    def _state(self, rx: float, ns: int, vehicle: str, state: dict) -> bool:
        s = self._fg.messages
        p, q = _vec3(state.get("p")), _quat(state.get("q"))
        if p is None or q is None:
            return False
        trail = self._trails.get(vehicle)
        if trail is None:
            trail = self._trails[vehicle] = Trail(collections.deque(maxlen=self.config.trail_points))
        if trail.last is None or np.linalg.norm(p - trail.last) >= self.config.trail_step_m:
            trail.last = p
            trail.points.append(s.Point3(x=p[0], y=p[1], z=p[2]))
        # Building messages nobody subscribed to is most of the cost: skip them.
        pose_ch, scene_ch = self._channel(vehicle, "pose"), self._channel(vehicle, "scene")
        if not (pose_ch.has_sinks() or scene_ch.has_sinks() or self._tf.has_sinks()):
            return True
        stamp = s.Timestamp.from_epoch_secs(rx)
        position = s.Vector3(x=p[0], y=p[1], z=p[2])
        orientation = s.Quaternion(x=q[1], y=q[2], z=q[3], w=q[0])
        body = body_frame(vehicle)
        pose_ch.log(s.PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME,
                                  pose=s.Pose(position=position, orientation=orientation)), log_time=ns)
        self._tf.log(s.FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=body,
                                      translation=position, rotation=orientation), log_time=ns)
        if scene_ch.has_sinks():
            scene_ch.log(s.SceneUpdate(entities=self._entities(rx, stamp, body, position, state, trail)),
                         log_time=ns)
        return True

    def _entities(self, rx: float, stamp: Any, body: str, position: Any, state: dict, trail: Trail) -> list:
        s = self._fg.messages
        identity = s.Pose(position=s.Vector3(), orientation=s.Quaternion(w=1.0))
        entities = [s.SceneEntity(
            timestamp=stamp, frame_id=body, id="vehicle", frame_locked=True,
            cubes=[s.CubePrimitive(pose=identity, size=s.Vector3(x=0.3, y=0.3, z=0.08),
                                   color=s.Color(r=0.2, g=0.4, b=0.9, a=0.9))],
            arrows=[s.ArrowPrimitive(pose=identity, shaft_length=0.3, shaft_diameter=0.03, head_length=0.1,
                                     head_diameter=0.07, color=s.Color(r=1.0, g=0.5, b=0.0, a=1.0))])]
        cov = position_block(state)
        shape = ellipsoid(cov, self.config.sigma_scale) if cov is not None else None
        if shape is not None:
            size, axes = shape
            entities.append(s.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="covariance", spheres=[
                s.SpherePrimitive(pose=s.Pose(position=position, orientation=s.Quaternion(
                    x=axes[1], y=axes[2], z=axes[3], w=axes[0])), size=s.Vector3(x=size[0], y=size[1], z=size[2]),
                    color=s.Color(r=0.9, g=0.9, b=0.2, a=0.35))]))
        lines = []
        # Foxglove keeps an entity until it is replaced: the trail (hundreds of points) goes
        # out at trail_hz, not with every state.
        if rx - trail.sent >= 1.0 / self.config.trail_hz:
            trail.sent = rx
            lines.append(("trail", list(trail.points), s.Color(r=0.3, g=0.8, b=1.0, a=0.8)))
        for key, color in (("reference", s.Color(r=0.2, g=1.0, b=0.2, a=0.9)),
                           ("horizon", s.Color(r=1.0, g=0.2, b=0.8, a=1.0))):
            points = _points(state.get(key))
            if points is not None:
                lines.append((key, [s.Point3(x=a, y=b, z=c) for a, b, c in points.tolist()], color))
        for name, points, color in lines:
            if len(points) >= 2:
                entities.append(s.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id=name, lines=[s.LinePrimitive(
                    thickness=0.03, color=color, pose=identity, points=points)]))
        return entities

    def _event(self, rx: float, ns: int, vehicle: str, event: dict) -> bool:
        s = self._fg.messages
        kind = str(event.get("kind", "event"))
        detail = {k: v for k, v in event.items() if k != "kind"}
        self._channel(vehicle, "events").log(s.Log(
            timestamp=s.Timestamp.from_epoch_secs(rx), level=getattr(s.LogLevel, event_level(kind)),
            message=f"{kind} {encode(detail).decode()}", name=vehicle), log_time=ns)
        return True
