"""Zenoh telemetry: what the vehicle tells ground stations, and nothing they can command.

Key space under ``<prefix>`` (default ``agile/<vehicle_id>``):

| key | kind | payload (JSON) |
|---|---|---|
| ``<prefix>/alive`` | liveliness token | — (presence: PUT on arrival, DELETE on departure) |
| ``<prefix>/state`` | put, ``state_hz`` | ``t`` s, ``p`` (3,) ENU m, ``v`` (3,) ENU m/s, ``q`` (4,) [w,x,y,z] body FLU→ENU, ``covariance`` (diag or full per config), ``health`` |
| ``<prefix>/setpoint`` | put, ``setpoint_hz`` | body rates (3,) FLU rad/s, thrust, source, solve_ms |
| ``<prefix>/health`` | put, ``health_hz`` | per-link health dicts |
| ``<prefix>/estimator`` | put, ``estimator_hz`` | innovations / gating counters |
| ``<prefix>/timing`` | put, ``timing_hz`` | latency / solve statistics |
| ``<prefix>/events`` | put, never decimated | state-machine transitions, failsafes |
| ``<prefix>/status`` | queryable | ``status_provider()`` |
| ``<prefix>/config`` | queryable | ``config_provider()`` |

The vehicle declares no subscriber and answers no query that changes anything: telemetry
is read-only by construction. ``publish`` is called from the control loop, so it only
rate-limits and appends to a bounded queue; a worker thread owns the Zenoh session, encodes
and puts. A session that cannot open is a health state (retried), never an exception in the
caller. The session part of the configuration (``SessionConfig``) is shared with the
ground station (``companion.ground``), so both ends are configured by one code path.

Security (eclipse-zenoh 1.10.2, each point run by tests/test_telemetry_security.py over
loopback with certificates made at test time; ``config/telemetry.example.toml`` is the
deployment it runs):

- TLS (``tls/`` endpoints, ``protocols = ["tls"]``): a ground that does not trust the
  vehicle's CA, trusts only public roots, connects with ``tcp/`` to the TLS port, or
  verifies the name against a certificate for another address gets no session: no
  presence, no sample, no reply to status/config (watched 1.5 s while the vehicle
  publishes at 100 Hz; an accepted ground has its first state ~0.02 s after opening).
- mTLS (``tls_mutual`` on the vehicle): refused without a client certificate, with one of
  another CA (even with an allowed common name), or with one that is not presented (the
  connecting side presents it only with its own ``tls_mutual``).
- ACL by certificate common name (needs mTLS) and by user name (``auth_dictionary_file``
  user/password, with or without client certificates): default deny; a principal allowed
  presence, state and status sees those and gets no reply from ``config`` (the
  queryable's declaration is not even sent to it); a CA-signed certificate whose name no
  policy lists sees nothing; wrong, missing or unknown credentials get no session.
- Nothing that could command the vehicle: no subscriber is declared (a probe's
  publisher on ``**`` matches nothing of the vehicle) and only ``status``/``config``
  answer queries, whatever their payload. There is no opt-in command path.
"""
from __future__ import annotations

import collections
import dataclasses
import enum
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zenoh

from .base import Clock

MODES = ("peer", "client", "router")

RATE_LIMITED_TOPICS = ("state", "setpoint", "health", "estimator", "timing")
"""Topics published at most at their configured ``<topic>_hz``."""

TOPICS = RATE_LIMITED_TOPICS + ("events",)
"""Every topic ``Telemetry.publish`` accepts; ``events`` is never decimated."""

# Low-latency topics skip Zenoh's batching; events get a priority above the streams so a
# failsafe notice is not queued behind state samples on a congested radio link.
_EXPRESS_TOPICS = frozenset({"state", "setpoint"})
_EVENT_PRIORITY = zenoh.Priority.INTERACTIVE_LOW
_QUERY_BACKLOG = 16


FILE_FIELDS = ("tls_root_ca", "tls_certificate", "tls_private_key", "auth_password_file", "auth_dictionary_file")
"""``SessionConfig`` fields that name files (resolved by ``resolve_session_files``)."""

@dataclass(frozen=True)
class SessionConfig:
    """How a process joins the Zenoh network (vehicle and ground station alike).

    Endpoints are Zenoh locators ``<proto>/<address>:<port>``, e.g. ``tcp/127.0.0.1:7447``
    or ``tls/192.168.1.10:7447``. ``listen`` absent (None) keeps Zenoh's default listener
    (peer: ``tcp/[::]:0``, router: ``tcp/[::]:7447``, on every interface); an empty list
    opens none (a ground station that only connects); otherwise exactly those endpoints.

    TLS: ``tls_root_ca`` validates the other side; ``tls_certificate`` / ``tls_private_key``
    are this node's identity, presented when listening and, with ``tls_mutual``, when
    connecting. On a listener ``tls_mutual`` refuses every client without a certificate
    signed by ``tls_root_ca`` (mTLS); on a connecting node it presents the certificate (a
    connecting node only presents it with ``tls_mutual``). ``tls_verify_name``: the
    certificate of a node connected to must name the address connected to (SAN).
    ``protocols`` whitelists transports (``["tls"]`` refuses plain TCP, also for
    ``listen``/``connect`` endpoints of this node).

    Credentials (Zenoh's user/password authentication, a challenge with the password as key,
    never sent in clear): ``auth_user`` with the password in ``auth_password_file`` (first
    line) is presented when connecting; ``auth_dictionary_file`` (``user:password`` lines) makes
    this node refuse every connecting node that does not present one of its entries. The
    password is read at open, so it is in no configuration echo (the ``config`` query).
    Secret files (``tls_private_key``, ``auth_password_file``, ``auth_dictionary_file``) are
    refused at open when group or others may access them (``chmod 600``, as ssh does).

    ``access_control`` is Zenoh's own ACL table (``enabled``, ``default_permission``,
    ``rules``, ``subjects``, ``policies``), passed through unchanged and validated by Zenoh.
    Subjects by ``cert_common_names`` need ``tls_mutual`` on the listener (no client
    certificate, no common name) and ``usernames`` an ``auth_dictionary_file``. A declared
    subscription or query is allowed only if its key expression is included in a rule's: a
    ground subscribing ``agile/*/state`` needs a rule on ``agile/*/state`` (or ``agile/*/**``),
    ``agile/alpha/**`` does not include it.

    File paths are absolute or relative; a relative one may not contain ``..`` (a file from
    an untrusted source must not reach out of its directory; the configuration loader
    resolves relative paths against the configuration file's directory with
    ``resolve_session_files``). Missing files are a failure to open (a health state), not
    a configuration error: the configuration can be checked away from the vehicle.
    """

    mode: str = field(default="peer", metadata={"choices": MODES})
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = True
    lease_ms: int = field(default=10000, metadata={"range": (200, 600000), "unit": "ms"})
    """Link lease announced to peers: a silent peer (radio loss) is dropped after it."""
    tls_root_ca: str = ""
    tls_certificate: str = ""
    tls_private_key: str = ""
    tls_mutual: bool = False
    tls_verify_name: bool = True
    protocols: tuple[str, ...] = ()
    auth_user: str = ""
    auth_password_file: str = ""
    auth_dictionary_file: str = ""
    access_control: Any = None

    def __post_init__(self) -> None:
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise ValueError("tls_certificate and tls_private_key go together (set both or neither)")
        if self.tls_mutual and not (self.tls_certificate and self.tls_root_ca):
            raise ValueError("tls_mutual needs tls_certificate, tls_private_key and tls_root_ca")
        if any(e.startswith("tls/") for e in self.listen or ()) and not self.tls_certificate:
            raise ValueError("a tls/ listen endpoint needs tls_certificate and tls_private_key")
        if bool(self.auth_user) != bool(self.auth_password_file):
            raise ValueError("auth_user and auth_password_file go together (set both or neither)")
        for name in FILE_FIELDS:
            path = Path(getattr(self, name))
            if not path.is_absolute() and ".." in path.parts:
                raise ValueError(f"{name} {str(path)!r}: a relative path may not contain '..'")
        if self.access_control is not None and not isinstance(self.access_control, dict):
            raise ValueError("access_control must be a table (Zenoh's ACL: enabled, rules, subjects, policies)")
        try:
            zenoh.Config.from_json5(zenoh_config_json5(self))
        except zenoh.ZError as e:
            raise ValueError(f"not a valid Zenoh configuration: {e}") from None


def resolve_session_files(table: dict, base_dir: str | Path, where: str = "session") -> dict:
    """Copy of a session TOML table (``SessionConfig`` keys) with its file paths made
    absolute: a relative path is taken from ``base_dir`` (the configuration file's
    directory) and refused (``ValueError`` naming ``where.<key>``) if it contains ``..`` or
    resolves, through symlinks, outside ``base_dir``. Absolute paths are kept: naming
    ``/etc/...`` is the operator's decision. Values that are not strings are left for
    the loader's type check."""
    base = Path(base_dir).resolve()
    out = dict(table)
    for name in FILE_FIELDS:
        value = table.get(name)
        if not isinstance(value, str) or not value or Path(value).is_absolute():
            continue
        if ".." in Path(value).parts:
            raise ValueError(f"key '{where}.{name}': {value!r}: a relative path may not contain '..'")
        resolved = (base / value).resolve()
        if not resolved.is_relative_to(base):
            raise ValueError(f"key '{where}.{name}': {value!r} resolves to {resolved}, outside {base}")
        out[name] = str(resolved)
    return out


def zenoh_config_json5(session: SessionConfig, password: str | None = None) -> str:
    """The Zenoh configuration (JSON5 text, here plain JSON) for ``session``; only the keys
    this project sets, everything else keeps Zenoh's defaults. ``password`` (what
    ``open_session`` reads from ``auth_password_file``) completes the credentials; without
    it they are left out (validation, display: no secret in the text)."""
    tls: dict[str, Any] = {}
    if session.tls_root_ca:
        tls["root_ca_certificate"] = session.tls_root_ca
    if session.tls_certificate:
        tls["listen_certificate"] = session.tls_certificate
        tls["listen_private_key"] = session.tls_private_key
        tls["connect_certificate"] = session.tls_certificate
        tls["connect_private_key"] = session.tls_private_key
    if tls:
        tls["enable_mtls"] = session.tls_mutual
        tls["verify_name_on_connect"] = session.tls_verify_name
    link: dict[str, Any] = {"tx": {"lease": session.lease_ms}}
    if tls:
        link["tls"] = tls
    if session.protocols:
        link["protocols"] = list(session.protocols)
    usrpwd: dict[str, Any] = {}
    if session.auth_dictionary_file:
        usrpwd["dictionary_file"] = session.auth_dictionary_file
    if session.auth_user and password is not None:
        usrpwd["user"] = session.auth_user
        usrpwd["password"] = password
    transport: dict[str, Any] = {"link": link}
    if usrpwd:
        transport["auth"] = {"usrpwd": usrpwd}
    cfg: dict[str, Any] = {
        "mode": session.mode,
        "connect": {"endpoints": list(session.connect)},
        "scouting": {"multicast": {"enabled": session.multicast_scouting}},
        "transport": transport,
    }
    if session.listen is not None:
        cfg["listen"] = {"endpoints": list(session.listen)}
    if session.access_control is not None:
        cfg["access_control"] = session.access_control
    return json.dumps(cfg, indent=2)


def _read_secret(name: str, path: str) -> str:
    """First line of a secret file that only its owner may access; ``zenoh.ZError`` otherwise."""
    _check_private(name, path)
    try:
        with open(path, encoding="utf-8") as f:
            secret = f.readline().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise zenoh.ZError(f"{name} {path}: cannot read: {e}") from None
    if not secret:
        raise zenoh.ZError(f"{name} {path}: empty")
    return secret


def _check_private(name: str, path: str) -> None:
    try:
        mode = os.stat(path).st_mode
    except OSError as e:
        raise zenoh.ZError(f"{name} {path}: {e.strerror}") from None
    if mode & 0o077:
        raise zenoh.ZError(f"{name} {path}: group or others may access it (mode {mode & 0o777:o}); chmod 600")


def open_session(session: SessionConfig) -> zenoh.Session:
    """Open a Zenoh session; raises ``zenoh.ZError`` with the reason when it cannot (bad
    endpoint, port in use, missing TLS file, a secret file others may read, no router in
    client mode). The password file is read here, so it never sits in a configuration."""
    for name in ("tls_private_key", "auth_dictionary_file"):  # secrets Zenoh reads itself
        if getattr(session, name):
            _check_private(name, getattr(session, name))
    password = _read_secret("auth_password_file", session.auth_password_file) if session.auth_user else None
    return zenoh.open(zenoh.Config.from_json5(zenoh_config_json5(session, password)))


def _jsonable(obj: Any) -> Any:
    """``json.dumps`` fallback: numpy arrays/scalars, dataclasses and enums as plain JSON."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.name
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


def encode(payload: Any) -> bytes:
    """Compact JSON bytes of ``payload``. Non-finite floats come out as ``NaN``/``Infinity``
    (valid JSON5, read by Python's ``json``): a diverged estimate stays visible."""
    return json.dumps(payload, default=_jsonable, separators=(",", ":")).encode()


@dataclass(frozen=True)
class TelemetryConfig:
    """The vehicle's telemetry: where it publishes, how often, how much it may buffer."""

    vehicle_id: str = "vehicle"
    prefix: str = ""
    """Key prefix; empty means ``agile/<vehicle_id>`` (what the ground's ``agile/*`` finds)."""
    session: SessionConfig = field(default_factory=SessionConfig)
    state_hz: float = field(default=50.0, metadata={"range": (0.1, 1000.0), "unit": "Hz"})
    setpoint_hz: float = field(default=50.0, metadata={"range": (0.1, 1000.0), "unit": "Hz"})
    health_hz: float = field(default=2.0, metadata={"range": (0.1, 1000.0), "unit": "Hz"})
    estimator_hz: float = field(default=5.0, metadata={"range": (0.1, 1000.0), "unit": "Hz"})
    timing_hz: float = field(default=2.0, metadata={"range": (0.1, 1000.0), "unit": "Hz"})
    state_covariance: str = field(default="diag", metadata={"choices": ("diag", "full")})
    """A (n, n) ``covariance`` in a state message is sent as its diagonal or in full."""
    queue_size: int = field(default=256, metadata={"range": (1, 100000)})
    worker_period_s: float = field(default=0.005, metadata={"range": (0.0005, 0.5), "unit": "s"})
    """The worker drains the queue this often. Polling, not a wake-up per message: waking a
    thread costs the caller ~20 us on this machine kind, a deque append ~1 us."""
    reopen_s: float = field(default=2.0, metadata={"range": (0.1, 600.0), "unit": "s"})
    """Wait between attempts to open a session that failed."""
    stop_timeout_s: float = field(default=2.0, metadata={"range": (0.1, 60.0), "unit": "s"})

    def __post_init__(self) -> None:
        try:
            zenoh.KeyExpr(self.key_prefix)
        except zenoh.ZError as e:
            raise ValueError(f"prefix {self.key_prefix!r} is not a Zenoh key expression: {e}") from None
        if any(c in self.key_prefix for c in "*$?#"):
            raise ValueError(f"prefix {self.key_prefix!r} must be a concrete key (no wildcards)")

    @property
    def key_prefix(self) -> str:
        return self.prefix or f"agile/{self.vehicle_id}"

    def rate_hz(self, topic: str) -> float:
        return getattr(self, f"{topic}_hz")


class Telemetry:
    """Publishes the service's telemetry on Zenoh without ever blocking the control loop.

    ``status_provider`` / ``config_provider`` answer the ``status`` / ``config`` queries;
    they are called on the telemetry worker thread (not the caller's), so they must be
    thread-safe and quick (return a snapshot). ``clock`` drives the per-topic rate limits.
    """

    def __init__(self, config: TelemetryConfig, status_provider: Callable[[], dict],
                 config_provider: Callable[[], dict], clock: Clock = time.monotonic) -> None:
        self.config = config
        self._status_provider = status_provider
        self._config_provider = config_provider
        self._clock = clock
        self._prefix = config.key_prefix
        self._period = {t: 1.0 / config.rate_hz(t) for t in RATE_LIMITED_TOPICS}
        self._due = {t: -math.inf for t in RATE_LIMITED_TOPICS}
        self._queue: collections.deque[tuple[str, Any]] = collections.deque(maxlen=config.queue_size)
        self._stopping = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        # Counters have one writer each: the caller's are touched only by publish (no lock
        # on the control loop's path), the worker's under the lock (read from any thread).
        self._caller_counts = {"dropped": 0, "decimated": 0}
        self._lock = threading.Lock()
        self._worker_counts = {"published": 0, "dropped": 0, "errors": 0, "queries": 0, "session_opens": 0}
        self._state = "stopped"
        self._error: str | None = None

    # -- caller side (control loop) ------------------------------------------------------

    def publish(self, topic: str, payload: dict) -> None:
        """Queue ``payload`` for ``<prefix>/<topic>``; returns at once.

        A rate-limited topic whose period has not elapsed is dropped here (``decimated``);
        a full queue drops its oldest entry (``dropped``). The payload is handed over: do
        not mutate it or its arrays afterwards. Meant for one calling thread (the control
        loop): the queue is safe from any thread, the rate limits and caller-side counters
        assume one. Raises ``ValueError`` for a topic not in ``TOPICS`` (a programming error,
        caught by the first test that publishes it).
        """
        period = self._period.get(topic)
        if period is not None:
            now = self._clock()
            due = self._due[topic]
            if now < due:
                self._caller_counts["decimated"] += 1
                return
            # Keep the long-run rate at exactly the configured one when the caller is
            # faster (due advances by one period), without bursting after a pause.
            self._due[topic] = due + period if now < due + period else now + period
        elif topic != "events":
            raise ValueError(f"unknown telemetry topic {topic!r}; topics: {', '.join(TOPICS)}")
        if len(self._queue) == self._queue.maxlen:
            self._caller_counts["dropped"] += 1
        self._queue.append((topic, payload))

    # -- lifecycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Start the worker; it opens the session (retrying every ``reopen_s`` on failure)
        and declares the publishers, the liveliness token and the queryables."""
        if self._thread is not None and self._thread.is_alive():
            return  # running, or abandoned by stop() inside Zenoh and not finished yet
        self._stopping.clear()
        self._set_state("starting", None)
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def wait_ready(self, timeout_s: float) -> bool:
        """True once the session is open and everything is declared (False on timeout)."""
        return self._ready.wait(timeout_s)

    def stop(self) -> None:
        """Undeclare everything and close the session, waiting at most ``stop_timeout_s``
        (a worker stuck inside Zenoh is abandoned: it is a daemon thread)."""
        if self._thread is None:
            return
        self._stopping.set()
        self._thread.join(self.config.stop_timeout_s)
        if self._thread.is_alive():
            self._set_state("error", f"worker did not stop within {self.config.stop_timeout_s} s")
            return
        self._set_state("stopped", self._error)
        self._thread = None

    @property
    def counters(self) -> dict[str, int]:
        """``published``, ``dropped`` (queue full, or queued while no session), ``decimated``
        (rate limit), ``errors`` (encode/put/provider failures), ``queries`` answered,
        ``session_opens``."""
        with self._lock:
            out = dict(self._worker_counts)
        out["dropped"] += self._caller_counts["dropped"]
        out["decimated"] = self._caller_counts["decimated"]
        return out

    def health(self) -> dict:
        """``state`` (stopped | starting | ok | error), the last ``error`` (text or None),
        ``queued`` entries, ``prefix`` and the counters."""
        with self._lock:
            state, error = self._state, self._error
        return {"state": state, "error": error, "queued": len(self._queue), "prefix": self._prefix,
                **self.counters}

    # -- worker ----------------------------------------------------------------------------

    def _set_state(self, state: str, error: str | None) -> None:
        with self._lock:
            self._state = state
            self._error = error

    def _count(self, key: str, error: str | None = None) -> None:
        with self._lock:
            self._worker_counts[key] += 1
            if error is not None:
                self._error = error

    def _run(self) -> None:
        while not self._stopping.is_set():
            try:
                session = open_session(self.config.session)
            except zenoh.ZError as e:
                self._set_state("error", f"cannot open Zenoh session: {e}")
                self._drop_queued()
                self._stopping.wait(self.config.reopen_s)
                continue
            declared: list[Any] = []
            try:
                publishers, queryables = self._declare(session, declared)
                self._count("session_opens")
                self._set_state("ok", None)
                self._ready.set()
                while not self._stopping.wait(self.config.worker_period_s):
                    self._serve(queryables)
                    self._drain(publishers)
                self._drain(publishers)  # what was queued before stop() still goes out
            except zenoh.ZError as e:
                self._set_state("error", f"Zenoh declaration failed: {e}")
                self._stopping.wait(self.config.reopen_s)
            finally:
                self._ready.clear()
                for entity in reversed(declared):
                    try:
                        entity.undeclare()
                    except zenoh.ZError:
                        pass  # gone with its session already; closing below is what matters
                session.close()

    def _declare(self, session: zenoh.Session, declared: list) -> tuple[dict, list]:
        publishers = {}
        for topic in TOPICS:
            publishers[topic] = session.declare_publisher(
                f"{self._prefix}/{topic}", encoding=zenoh.Encoding.APPLICATION_JSON,
                express=topic in _EXPRESS_TOPICS,
                priority=_EVENT_PRIORITY if topic == "events" else zenoh.Priority.DATA)
            declared.append(publishers[topic])
        # Queries land in ring channels served by this worker: the providers never run on a
        # Zenoh thread, and a query flood drops old queries instead of stalling Zenoh.
        queryables = []
        for name, provider in (("status", self._status_provider), ("config", self._config_provider)):
            key = f"{self._prefix}/{name}"
            queryable = session.declare_queryable(key, zenoh.handlers.RingChannel(_QUERY_BACKLOG))
            declared.append(queryable)
            queryables.append((key, queryable, provider))
        # Presence last: a ground station that sees the vehicle can query it at once.
        declared.append(session.liveliness().declare_token(f"{self._prefix}/alive"))
        return publishers, queryables

    def _serve(self, queryables: list) -> None:
        for key, queryable, provider in queryables:
            while (query := queryable.try_recv()) is not None:
                with query:
                    self._count("queries")
                    try:
                        body = encode(provider())
                    except Exception as e:  # a provider bug is the asker's answer, not the worker's death
                        self._count("errors", f"{key}: {type(e).__name__}: {e}")
                        query.reply_err(f"{type(e).__name__}: {e}")
                        continue
                    query.reply(key, body, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _drain(self, publishers: dict[str, zenoh.Publisher]) -> None:
        while True:
            try:
                topic, payload = self._queue.popleft()
            except IndexError:
                return
            try:
                body = encode(self._shape(topic, payload))
            except (TypeError, ValueError) as e:
                self._count("errors", f"{topic}: cannot encode: {e}")
                continue
            try:
                publishers[topic].put(body)
            except zenoh.ZError as e:
                self._count("errors", f"{topic}: put failed: {e}")
                continue
            self._count("published")

    def _shape(self, topic: str, payload: dict) -> dict:
        """Per-topic reshaping done off the caller's thread (state covariance diag/full)."""
        if topic != "state" or self.config.state_covariance == "full":
            return payload
        cov = payload.get("covariance")
        if isinstance(cov, np.ndarray) and cov.ndim == 2:
            return {**payload, "covariance": np.diag(cov)}
        return payload

    def _drop_queued(self) -> None:
        """Without a session nothing can be sent: count what is queued as dropped."""
        n = len(self._queue)
        self._queue.clear()
        with self._lock:
            self._worker_counts["dropped"] += n
