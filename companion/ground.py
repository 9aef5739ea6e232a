"""Ground-station view of the vehicles' Zenoh telemetry (``companion ground``).

Vehicles are found by their liveliness tokens ``<pattern>/alive`` (a one-shot
``liveliness().get`` for those already present, a liveliness subscriber with history for
arrivals and departures); their ``state``, ``health``, ``timing`` and ``events`` topics
(``links.telemetry``) are subscribed with one wildcard subscriber per topic. ``GroundView``
keeps the latest data per vehicle and renders rows without a terminal; ``run_ground`` is the
refreshing table / JSON-lines loop. The ground only listens and queries ``status``/``config``:
there is nothing on the wire it could command the vehicle with.

Without ``connect`` endpoints the ground finds vehicles by Zenoh's multicast scouting (where
the network allows it) and says on stderr when it found none within ``discover_timeout_s``.
Two vehicles publishing under one id would have their telemetry merged into one row: each
vehicle's ``status`` queryable is asked with every replier's answer kept, and more than one
answering Zenoh session is reported (``instances`` in the rows, a line on stderr).
With ``--foxglove`` the same subscriptions (plus ``setpoint`` and ``estimator``) also feed a
Foxglove WebSocket (``companion.foxglove_bridge``).

A locked-down ground (``config/telemetry.example.toml``) connects only (``listen = []``:
no listener anyone could feed it fake vehicles through), over ``tls`` with its client
certificate (``tls_mutual``) or ``auth_user``/``auth_password_file``. ``ground_table``
reads its TOML files with certificate paths resolved against each file's directory.
"""
from __future__ import annotations

import collections
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, TextIO

import zenoh

from links.base import Clock
from links.telemetry import SessionConfig, open_session, resolve_session_files

from .config import ConfigError, load_toml, merge

if TYPE_CHECKING:
    from .foxglove_bridge import FoxgloveBridge, FoxgloveConfig

SUBSCRIBED_TOPICS = ("state", "health", "timing", "events")
SINK_TOPICS = ("setpoint", "estimator")
"""Subscribed only for a sink (the Foxglove bridge): the table does not show them."""

Sink = Callable[[str, str, dict], None]
"""``(vehicle key, topic, payload)``, called on Zenoh threads: must return at once."""


@dataclass(frozen=True)
class GroundConfig:
    """What the ground station watches and how it joins the network (same ``SessionConfig``
    as the vehicle's telemetry: typically ``connect`` to the vehicle's or a router's
    endpoint)."""

    pattern: str = "agile/*"
    """Key expression of the vehicles' prefixes (``agile/<vehicle_id>`` by default)."""
    session: SessionConfig = field(default_factory=SessionConfig)
    refresh_hz: float = field(default=2.0, metadata={"range": (0.1, 50.0), "unit": "Hz"})
    stale_s: float = field(default=1.0, metadata={"range": (0.01, 600.0), "unit": "s"})
    """State older than this is flagged stale in the table."""
    rate_window_s: float = field(default=2.0, metadata={"range": (0.1, 60.0), "unit": "s"})
    events_kept: int = field(default=20, metadata={"range": (1, 10000)})
    discover_timeout_s: float = field(default=1.0, metadata={"range": (0.01, 60.0), "unit": "s"})
    instances_check_s: float = field(default=5.0, metadata={"range": (0.1, 3600.0), "unit": "s"})
    """How often each vehicle's id is checked for more than one answering session."""

    def __post_init__(self) -> None:
        try:
            zenoh.KeyExpr(self.pattern)
        except zenoh.ZError as e:
            raise ValueError(f"pattern {self.pattern!r} is not a Zenoh key expression: {e}") from None


def ground_table(paths: Iterable[str | Path]) -> dict:
    """The ``[ground]`` tables of ``paths`` merged in order, each file's
    ``[ground.session]`` file paths resolved against that file's directory (relative paths
    may not leave it, see ``links.telemetry.resolve_session_files``); build it with
    ``build(GroundConfig, table, ...)``. TOML only: nothing in the files is executed."""
    table: dict = {}
    for path in map(Path, paths):
        ground = load_toml(path).get("ground", {})
        if isinstance(ground, dict) and isinstance(ground.get("session"), dict):
            try:
                ground = {**ground, "session": resolve_session_files(ground["session"], path.parent, "ground.session")}
            except ValueError as e:
                raise ConfigError(f"{path}: {e}") from None
        table = merge(table, ground)
    return table


def discover(session: zenoh.Session, pattern: str = "agile/*", timeout_s: float = 1.0) -> list[str]:
    """Prefixes of the vehicles present now (their liveliness tokens), sorted."""
    replies = session.liveliness().get(f"{pattern}/alive", timeout=timeout_s)
    return sorted({str(r.ok.key_expr).removesuffix("/alive") for r in replies if r.ok is not None})


def answering_sessions(session: zenoh.Session, vehicle: str, timeout_s: float = 1.0) -> set[str]:
    """Zenoh ids of the sessions answering ``<vehicle>/status``. Liveliness tokens of one key
    are merged, so this is how two vehicles under one id show: every reply is kept."""
    replies = session.get(f"{vehicle}/status", timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return {str(r.replier_id.zid) for r in replies if r.ok is not None and r.replier_id is not None}


def discovery_summary(session: SessionConfig) -> str:
    """How the ground looked for vehicles, for the 'no vehicle found' message."""
    scouting = "multicast scouting on" if session.multicast_scouting else "multicast scouting off"
    connect = ", ".join(session.connect) if session.connect else "none"
    return f"{scouting}; connect: {connect}; mode {session.mode}"


@dataclass
class VehicleView:
    """Latest telemetry of one vehicle; ``*_rx`` are arrival times on the ground's clock."""

    key: str
    alive: bool = False
    alive_changed_rx: float | None = None
    state: dict | None = None
    state_rx: float | None = None
    state_count: int = 0
    health: dict | None = None
    timing: dict | None = None
    events: collections.deque = field(default_factory=collections.deque)
    bad_payloads: int = 0
    state_arrivals: collections.deque = field(default_factory=collections.deque)
    instances: int | None = None
    """Sessions answering under this key at the last check (None: not checked yet)."""
    instances_rx: float | None = None


def health_summary(health: dict | None) -> str:
    """'ok' when every link reports ``state == "ok"``, else the links that do not
    (``name:state``); '-' before the first health message."""
    if not health:
        return "-"
    bad = [f"{name}:{h.get('state')}" for name, h in sorted(health.items())
           if isinstance(h, dict) and "state" in h and h["state"] != "ok"]
    return " ".join(bad) if bad else "ok"


class GroundView:
    """Per-vehicle telemetry, fed by Zenoh callbacks, read by ``rows()`` (thread-safe)."""

    def __init__(self, config: GroundConfig, clock: Clock = time.monotonic, sink: Sink | None = None) -> None:
        self.config = config
        self._clock = clock
        self._sink = sink
        self._lock = threading.Lock()
        self._vehicles: dict[str, VehicleView] = {}
        self._new_events: collections.deque = collections.deque(maxlen=10 * config.events_kept)
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []

    def start(self) -> None:
        """Open the session and subscribe; raises ``zenoh.ZError`` if it cannot open."""
        self._session = open_session(self.config.session)
        p = self.config.pattern
        # Subscribe before asking who is there, so no arrival or departure falls between.
        self._declared.append(self._session.liveliness().declare_subscriber(
            f"{p}/alive", self._on_liveliness, history=True))
        for topic in SUBSCRIBED_TOPICS + (SINK_TOPICS if self._sink is not None else ()):
            self._declared.append(self._session.declare_subscriber(f"{p}/{topic}", self._on_sample))
        present = discover(self._session, p, self.config.discover_timeout_s)
        now = self._clock()
        with self._lock:
            for key in present:
                if key not in self._vehicles:  # else a liveliness sample said it more recently
                    view = self._vehicle(key)
                    view.alive, view.alive_changed_rx = True, now

    def stop(self) -> None:
        """Undeclare and close (before interpreter exit: no callback may run during it)."""
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def check_instances(self) -> list[tuple[str, int]]:
        """Ask each alive vehicle not checked within ``instances_check_s`` how many sessions
        answer under its key (blocking up to ``discover_timeout_s`` per vehicle: call it from
        the refresh loop, never a callback); returns the (key, n) newly found with n > 1 (a
        count that changed since the last check)."""
        now = self._clock()
        with self._lock:
            due = [k for k, v in self._vehicles.items() if v.alive and
                   (v.instances_rx is None or now - v.instances_rx >= self.config.instances_check_s)]
        found = []
        for key in due:
            n = len(answering_sessions(self._session, key, self.config.discover_timeout_s))
            with self._lock:
                view = self._vehicle(key)
                before = view.instances
                view.instances, view.instances_rx = n, self._clock()
            if n > 1 and n != before:
                found.append((key, n))
        return found

    def query(self, vehicle: str, what: str = "status", timeout_s: float = 1.0) -> dict | None:
        """The vehicle's ``status`` or ``config`` answer, None if it did not answer."""
        for reply in self._session.get(f"{vehicle}/{what}", timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    # -- Zenoh callbacks (Zenoh threads) --------------------------------------------------

    def _vehicle(self, key: str) -> VehicleView:
        view = self._vehicles.get(key)
        if view is None:
            view = self._vehicles[key] = VehicleView(key, events=collections.deque(maxlen=self.config.events_kept))
        return view

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        now = self._clock()
        key = str(sample.key_expr).removesuffix("/alive")
        with self._lock:
            view = self._vehicle(key)
            view.alive = sample.kind == zenoh.SampleKind.PUT
            view.alive_changed_rx = now

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = self._clock()
        key, _, topic = str(sample.key_expr).rpartition("/")
        try:
            payload = json.loads(sample.payload.to_bytes())
        except ValueError:
            payload = None
        with self._lock:
            view = self._vehicle(key)
            if not isinstance(payload, dict):
                view.bad_payloads += 1
            elif topic == "state":
                view.state, view.state_rx = payload, now
                view.state_count += 1
                view.state_arrivals.append(now)
                while view.state_arrivals[0] < now - self.config.rate_window_s:
                    view.state_arrivals.popleft()
            elif topic == "health":
                view.health = payload
            elif topic == "timing":
                view.timing = payload
            elif topic == "events":
                view.events.append((now, payload))
                self._new_events.append({"vehicle": key, "rx": now, "event": payload})
        if self._sink is not None and isinstance(payload, dict):
            self._sink(key, topic, payload)

    # -- reading ---------------------------------------------------------------------------

    def vehicle(self, key: str) -> VehicleView | None:
        """A copy of one vehicle's view (None if never seen)."""
        with self._lock:
            view = self._vehicles.get(key)
            if view is None:
                return None
            return VehicleView(**{**view.__dict__, "events": collections.deque(view.events),
                                  "state_arrivals": collections.deque(view.state_arrivals)})

    def take_events(self) -> list[dict]:
        """Events received since the last call (``vehicle``, ``rx``, ``event``), oldest first."""
        with self._lock:
            out = list(self._new_events)
            self._new_events.clear()
        return out

    def rows(self) -> list[dict]:
        """One summary per vehicle, sorted by key: ``vehicle``, ``alive``, ``state_age_s``,
        ``stale``, ``rate_hz`` (state arrivals over ``rate_window_s``), ``t`` (vehicle clock),
        ``position`` [x, y, z] ENU m, ``speed_mps``, ``health``, ``latency_ms``, ``last_event``."""
        now = self._clock()
        with self._lock:
            return [self._row(v, now) for _, v in sorted(self._vehicles.items())]

    def _row(self, v: VehicleView, now: float) -> dict:
        state = v.state or {}
        age = None if v.state_rx is None else now - v.state_rx
        arrivals = [t for t in v.state_arrivals if t >= now - self.config.rate_window_s]
        if len(arrivals) == v.state_count and len(arrivals) >= 2 and arrivals[-1] > arrivals[0]:
            # Seen for less than a window: the rate over what has been seen.
            rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
        else:
            rate = len(arrivals) / self.config.rate_window_s
        vel = state.get("v")
        speed = math.sqrt(sum(c * c for c in vel)) if isinstance(vel, list) and len(vel) == 3 else None
        timing = v.timing or {}
        last_event = v.events[-1][1] if v.events else None
        return {
            "vehicle": v.key,
            "alive": v.alive,
            "state_age_s": age,
            "stale": age is None or age > self.config.stale_s,
            "rate_hz": rate,
            "t": state.get("t"),
            "position": state.get("p"),
            "speed_mps": speed,
            "health": health_summary(v.health),
            "latency_ms": timing.get("latency_ms_median"),
            "last_event": last_event,
            "bad_payloads": v.bad_payloads,
            "instances": v.instances,
        }


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def render_table(rows: list[dict]) -> str:
    """The rows as a fixed-width text table (one header line, one line per vehicle)."""
    head = f"{'vehicle':<20} {'alive':<5} {'age s':>6} {'Hz':>5} {'x m':>8} {'y m':>8} {'z m':>8} " \
           f"{'|v| m/s':>7} {'lat ms':>6}  {'health':<16} last event"
    lines = [head]
    for r in rows:
        p = r["position"] if isinstance(r["position"], list) and len(r["position"]) == 3 else [None] * 3
        age = _fmt(r["state_age_s"], ".2f") + ("!" if r["stale"] and r["state_age_s"] is not None else "")
        event = "-" if r["last_event"] is None else json.dumps(r["last_event"], separators=(",", ":"))[:40]
        name = r["vehicle"] if (r.get("instances") or 0) <= 1 else f"{r['vehicle']} x{r['instances']}!"
        lines.append(f"{name:<20} {'yes' if r['alive'] else 'no':<5} {age:>6} {r['rate_hz']:>5.1f} "
                     f"{_fmt(p[0], '.2f'):>8} {_fmt(p[1], '.2f'):>8} {_fmt(p[2], '.2f'):>8} "
                     f"{_fmt(r['speed_mps'], '.2f'):>7} {_fmt(r['latency_ms'], '.2f'):>6}  "
                     f"{r['health']:<16} {event}")
    return "\n".join(lines) + "\n"


def open_foxglove(foxglove: FoxgloveConfig, err: TextIO) -> FoxgloveBridge | None:
    """A started Foxglove bridge (its address said on ``err``), or None with the reason."""
    from .foxglove_bridge import FoxgloveBridge

    bridge = FoxgloveBridge(foxglove)
    try:
        bridge.start()
    except Exception as e:  # foxglove-sdk missing, port in use: the SDK's own error types
        print(f"companion ground: cannot start the Foxglove server on {foxglove.host}:{foxglove.port}: {e}", file=err)
        return None
    print(f"companion ground: Foxglove WebSocket on ws://{foxglove.host}:{bridge.port}", file=err)
    return bridge


@dataclass
class FoxgloveGround:
    """A ground view feeding a Foxglove bridge in the background (``serve_foxglove``)."""

    view: GroundView
    bridge: FoxgloveBridge
    err: TextIO

    def stop(self) -> None:
        """Unsubscribe, stop the server, and say the bridge's counters on ``err``."""
        self.view.stop()
        self.bridge.stop()
        print(f"companion ground: foxglove {json.dumps(self.bridge.health())}", file=self.err)


def serve_foxglove(config: GroundConfig, foxglove: FoxgloveConfig, err: TextIO | None = None) -> FoxgloveGround | None:
    """Serve the vehicles' telemetry on a Foxglove WebSocket in the background, without the
    table (``companion sitl --foxglove``); None (the reason on ``err``) when the server or the
    Zenoh session cannot open."""
    err = sys.stderr if err is None else err
    bridge = open_foxglove(foxglove, err)
    if bridge is None:
        return None
    view = GroundView(config, sink=bridge.submit)
    try:
        view.start()
    except zenoh.ZError as e:
        print(f"companion ground: cannot open the Zenoh session: {e}", file=err)
        bridge.stop()
        return None
    return FoxgloveGround(view, bridge, err)


def run_ground(config: GroundConfig, duration_s: float | None = None, as_json: bool = False,
               out: TextIO = sys.stdout, clock: Clock = time.monotonic,
               foxglove: FoxgloveConfig | None = None, err: TextIO | None = None) -> int:
    """Show the vehicles' telemetry until ``duration_s`` (None: until Ctrl-C); returns the
    exit code (1 if the session or the Foxglove server cannot open). Text: a table refreshed
    at ``refresh_hz`` (redrawn in place on a terminal). ``as_json``: per refresh one JSON
    object per vehicle (``rows()`` keys plus ``ground_t``), ``{"ground_t", "vehicles": []}``
    while there is none, and one ``{"vehicle", "rx", "event"}`` line per event. On ``err``
    (stderr): no vehicle found after discovery, ids answered by several sessions, the
    Foxglove address and, at the end, its counters. ``foxglove``: also serve the telemetry
    on a Foxglove WebSocket."""
    err = sys.stderr if err is None else err
    bridge = None
    if foxglove is not None:
        bridge = open_foxglove(foxglove, err)
        if bridge is None:
            return 1
    view = GroundView(config, clock, sink=None if bridge is None else bridge.submit)
    try:
        view.start()
    except zenoh.ZError as e:
        print(f"companion ground: cannot open the Zenoh session: {e}", file=err)
        if bridge is not None:
            bridge.stop()
        return 1
    if not view.rows():
        print(f"companion ground: no vehicle found on {config.pattern} within {config.discover_timeout_s:g} s "
              f"({discovery_summary(config.session)}); still listening", file=err)
    err.flush()
    period = 1.0 / config.refresh_hz
    redraw = not as_json and out.isatty()
    t_end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while True:
            for key, n in view.check_instances():
                print(f"companion ground: {n} sessions answer as {key}: two vehicles share one id, "
                      "their telemetry is merged in one row", file=err)
            if as_json:
                for e in view.take_events():
                    out.write(json.dumps(e) + "\n")
                now = clock()
                rows = view.rows()
                for row in rows:
                    out.write(json.dumps({"ground_t": now, **row}) + "\n")
                if not rows:
                    out.write(json.dumps({"ground_t": now, "vehicles": []}) + "\n")
            else:
                out.write(("\x1b[H\x1b[2J" if redraw else "\n") + render_table(view.rows()))
            out.flush()
            wait = period if t_end is None else min(period, t_end - time.monotonic())
            if wait <= 0:
                break
            time.sleep(wait)
    except KeyboardInterrupt:
        pass
    finally:
        view.stop()
        if bridge is not None:
            bridge.stop()
            print(f"companion ground: foxglove {json.dumps(bridge.health())}", file=err)
    return 0
