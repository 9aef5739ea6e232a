"""Locked-down telemetry: who can read what, over loopback only (127.0.0.1, multicast
scouting off, free ports, every wait bounded).

Certificates are made at test time (tests/certs.py, openssl). A peer that is refused sees
nothing for ``DENY_WAIT_S`` while the vehicle publishes at 100 Hz (a peer let in sees the
first state well within it), and its queries return no reply. What each case measured is
printed (``pytest -s``).
"""
from __future__ import annotations

import dataclasses
import json
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from certs import Cert, Pki, make_pki
from companion.config import ConfigError, build, load_toml
from companion.ground import GroundConfig, GroundView, ground_table
from links.telemetry import SessionConfig, Telemetry, TelemetryConfig, open_session, resolve_session_files, zenoh_config_json5
from companion.loopback import free_tcp_port as free_port
from conftest import wait_for

ROOT = Path(__file__).resolve().parents[1]
DENY_WAIT_S = 1.5
QUERY_TIMEOUT_S = 0.5
VEHICLE = "agile/alpha"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


class Vehicle:
    """A started ``Telemetry`` fed by its own 100 Hz loop: state, health and events."""

    def __init__(self, session: SessionConfig, vehicle_id: str = "alpha") -> None:
        self.config = TelemetryConfig(vehicle_id=vehicle_id, session=session)
        self.telemetry = Telemetry(self.config, lambda: {"vehicle": vehicle_id, "telemetry": self.telemetry.health()},
                                   lambda: dataclasses.asdict(self.config))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> "Vehicle":
        self.telemetry.start()
        assert self.telemetry.wait_ready(5.0), self.telemetry.health()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.telemetry.stop()

    def _loop(self) -> None:
        i = 0
        while not self._stop.wait(0.01):
            self.telemetry.publish("state", {"t": i * 0.01, "p": np.array([0.0, 0.0, 1.0]), "v": np.zeros(3),
                                             "q": np.array([1.0, 0.0, 0.0, 0.0])})
            self.telemetry.publish("health", {"gnss": {"state": "ok"}})
            if i % 10 == 0:
                self.telemetry.publish("events", {"kind": "tick", "i": i})
            i += 1


def vehicle_session(pki: Pki, port: int, cert: Cert | None = None, **kw) -> SessionConfig:
    cert = cert or pki.vehicle
    return SessionConfig(listen=(f"tls/127.0.0.1:{port}",), multicast_scouting=False, lease_ms=1000,
                         protocols=("tls",), tls_root_ca=pki.ca.cert, tls_certificate=cert.cert,
                         tls_private_key=cert.key, **kw)


def ground_session(endpoint: str, ca: Cert | None = None, cert: Cert | None = None, **kw) -> SessionConfig:
    """A ground that only connects (no listener); ``cert`` presented (mTLS) when given."""
    tls = {} if ca is None else {"tls_root_ca": ca.cert}
    if cert is not None:
        tls.update(tls_certificate=cert.cert, tls_private_key=cert.key, tls_mutual=True)
    return SessionConfig(connect=(endpoint,), listen=(), multicast_scouting=False, lease_ms=1000, **tls, **kw)


def start_ground(session: SessionConfig) -> GroundView:
    view = GroundView(GroundConfig(session=session, discover_timeout_s=0.3))
    view.start()
    return view


def stop_grounds(views: dict[str, GroundView]) -> None:
    for view in views.values():
        view.stop()


def sees_state(view: GroundView) -> bool:
    return (v := view.vehicle(VEHICLE)) is not None and v.state_count > 0


def assert_sees_nothing(name: str, view: GroundView) -> None:
    assert view.vehicle(VEHICLE) is None, f"{name} saw {view.vehicle(VEHICLE)}"
    assert view.rows() == [], name
    for what in ("status", "config"):
        assert view.query(VEHICLE, what, QUERY_TIMEOUT_S) is None, f"{name} got an answer to {what}"


def run_cases(allowed: dict[str, SessionConfig], refused: dict[str, SessionConfig]) -> dict[str, GroundView]:
    """The allowed grounds, one after the other, see state within ``DENY_WAIT_S`` of their
    start; then the refused ones, all started, see nothing for ``DENY_WAIT_S`` after
    the last start and get no answer to status/config. Returns the allowed views, open."""
    views: dict[str, GroundView] = {}
    try:
        for name, session in allowed.items():
            t0 = time.monotonic()
            views[name] = start_ground(session)
            t_open = time.monotonic() - t0
            assert wait_for(lambda: sees_state(views[name]), DENY_WAIT_S), f"{name} saw no state: {views[name].rows()}"
            print(f"{name}: session open after {t_open:.3f} s, first state after {time.monotonic() - t0:.3f} s")
        denied: dict[str, GroundView] = {}
        try:
            for name, session in refused.items():
                t0 = time.monotonic()
                denied[name] = start_ground(session)
                print(f"{name}: session open after {time.monotonic() - t0:.3f} s")
            time.sleep(DENY_WAIT_S)
            for name, view in denied.items():
                assert_sees_nothing(name, view)
                print(f"{name}: nothing in {DENY_WAIT_S} s, no reply to status/config")
        finally:
            stop_grounds(denied)
    except BaseException:
        stop_grounds(views)
        raise
    return views


# -- TLS -------------------------------------------------------------------------------------

def test_tls_only_a_ground_trusting_the_fleet_ca_connects(pki):
    port = free_port()
    tls, tcp = f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{port}"
    with Vehicle(vehicle_session(pki, port)):
        views = run_cases(
            allowed={"fleet CA": ground_session(tls, pki.ca)},
            refused={"untrusted CA": ground_session(tls, pki.rogue_ca),
                     "no CA configured": ground_session(tls),
                     "plain TCP": ground_session(tcp)})
        try:
            view = views["fleet CA"]
            assert view.query(VEHICLE, "status", 2.0)["vehicle"] == "alpha"
            assert view.query(VEHICLE, "config", 2.0)["vehicle_id"] == "alpha"
        finally:
            stop_grounds(views)


def test_tls_the_vehicle_certificate_must_name_the_address(pki):
    port = free_port()
    tls = f"tls/127.0.0.1:{port}"
    with Vehicle(vehicle_session(pki, port, cert=pki.misnamed)):  # SAN elsewhere.agile.local only
        stop_grounds(run_cases(allowed={"name not verified": ground_session(tls, pki.ca, tls_verify_name=False)},
                               refused={"name verified": ground_session(tls, pki.ca)}))


def test_plain_tcp_cannot_be_opened_when_protocols_say_tls(pki):
    with pytest.raises(zenoh.ZError, match="(?i)unsupported protocol"):
        open_session(SessionConfig(listen=("tcp/127.0.0.1:0",), multicast_scouting=False, protocols=("tls",)))


def test_mtls_refuses_clients_without_a_certificate_of_the_ca(pki):
    port = free_port()
    tls = f"tls/127.0.0.1:{port}"
    with Vehicle(vehicle_session(pki, port, tls_mutual=True)):
        stop_grounds(run_cases(
            allowed={"CA-signed client certificate": ground_session(tls, pki.ca, pki.ground)},
            refused={"no client certificate": ground_session(tls, pki.ca),
                     "certificate of another CA, same CN": ground_session(tls, pki.ca, pki.intruder),
                     "certificate not presented (tls_mutual off)": SessionConfig(
                         connect=(tls,), listen=(), multicast_scouting=False, tls_root_ca=pki.ca.cert,
                         tls_certificate=pki.ground.cert, tls_private_key=pki.ground.key)}))


# -- access control --------------------------------------------------------------------------

def example_tables() -> dict:
    return load_toml(ROOT / "config" / "telemetry.example.toml")


def test_example_config_acl_by_certificate_common_name(pki):
    """The shipped example, endpoints and certificates swapped for loopback and test ones:
    the operator's ground reads everything, the viewer state and status but not config
    (its queryable is not even visible to it), a CA-signed stranger nothing."""
    port = free_port()
    tables = example_tables()
    vehicle_table = {**tables["telemetry"]["session"], "listen": [f"tls/127.0.0.1:{port}"], "lease_ms": 1000,
                     "tls_root_ca": pki.ca.cert, "tls_certificate": pki.vehicle.cert,
                     "tls_private_key": pki.vehicle.key}
    tel = build(TelemetryConfig, {**tables["telemetry"], "session": vehicle_table}, "example", "telemetry")
    assert tel.key_prefix == VEHICLE and tel.session.tls_mutual and tel.session.access_control["enabled"]

    def ground(cert: Cert) -> SessionConfig:
        table = {**tables["ground"]["session"], "connect": [f"tls/127.0.0.1:{port}"], "lease_ms": 1000,
                 "tls_root_ca": pki.ca.cert, "tls_certificate": cert.cert, "tls_private_key": cert.key}
        return build(GroundConfig, {**tables["ground"], "session": table}, "example", "ground").session

    with Vehicle(tel.session):
        views = run_cases(allowed={"operator": ground(pki.ground), "viewer": ground(pki.viewer)},
                          refused={"CA-signed, no policy": ground(pki.misnamed)})
        try:
            operator, viewer = views["operator"], views["viewer"]
            assert wait_for(lambda: operator.vehicle(VEHICLE).events and operator.vehicle(VEHICLE).health, 2.0)
            assert operator.query(VEHICLE, "config", 2.0)["vehicle_id"] == "alpha"
            assert operator.query(VEHICLE, "status", 2.0)["vehicle"] == "alpha"
            assert viewer.vehicle(VEHICLE).alive
            assert viewer.query(VEHICLE, "status", 2.0)["vehicle"] == "alpha"
            assert viewer.query(VEHICLE, "config", QUERY_TIMEOUT_S) is None
            v = viewer.vehicle(VEHICLE)
            assert v.state_count > 0 and not v.events and v.health is None
        finally:
            stop_grounds(views)
        # Which queryables each principal knows of (the ACL filters their declarations).
        for cert, visible in ((pki.ground, {"status", "config"}), (pki.viewer, {"status"})):
            probe = open_session(ground(cert))
            try:
                queriers = {what: probe.declare_querier(f"{VEHICLE}/{what}") for what in ("status", "config")}
                assert wait_for(lambda: queriers["status"].matching_status.matching, 2.0)
                time.sleep(0.2)
                assert {w for w, q in queriers.items() if q.matching_status.matching} == visible
                for q in queriers.values():
                    q.undeclare()
            finally:
                probe.close()


def test_example_config_is_what_the_acl_test_runs():
    """Guards the test above: it replaced endpoints and files only, so the example keeps
    the locked-down settings it documents."""
    tables = example_tables()
    tel = build(TelemetryConfig, tables["telemetry"], "example", "telemetry").session
    ground = build(GroundConfig, tables["ground"], "example", "ground").session
    assert tel.protocols == ("tls",) and tel.tls_mutual and tel.tls_verify_name
    assert tel.access_control["default_permission"] == "deny" and not tel.multicast_scouting
    assert ground.listen == () and ground.tls_mutual and ground.protocols == ("tls",)
    messages_in = {m for r in tel.access_control["rules"] if "ingress" in r["flows"] for m in r["messages"]}
    assert messages_in.isdisjoint({"put", "delete", "reply", "declare_queryable", "liveliness_token"})


def test_credentials_and_acl_by_username(pki, tmp_path):
    """User/password over TLS (no client certificates): wrong or missing credentials are
    refused; a restricted user reads state but cannot reach config. The password is in no
    configuration text, status or config answer."""
    port = free_port()
    tls = f"tls/127.0.0.1:{port}"
    users = tmp_path / "users.txt"
    users.write_text("ground:correct horse battery\nviewer:staple\n")
    users.chmod(0o600)

    def password_file(name: str, text: str) -> str:
        path = tmp_path / name
        path.write_text(text + "\n")
        path.chmod(0o600)
        return str(path)

    acl = example_tables()["telemetry"]["session"]["access_control"]
    acl = {**acl, "subjects": [{"id": "ground-station", "usernames": ["ground"]}, {"id": "viewer", "usernames": ["viewer"]}]}
    session = vehicle_session(pki, port, auth_dictionary_file=str(users), access_control=acl)
    with Vehicle(session):
        views = run_cases(
            allowed={"operator": ground_session(tls, pki.ca, auth_user="ground",
                                                auth_password_file=password_file("g", "correct horse battery")),
                     "viewer": ground_session(tls, pki.ca, auth_user="viewer",
                                              auth_password_file=password_file("v", "staple"))},
            refused={"wrong password": ground_session(tls, pki.ca, auth_user="ground",
                                                      auth_password_file=password_file("w", "wrong")),
                     "no credentials": ground_session(tls, pki.ca),
                     "unknown user": ground_session(tls, pki.ca, auth_user="mallory",
                                                    auth_password_file=password_file("m", "staple"))})
        try:
            config = views["operator"].query(VEHICLE, "config", 2.0)
            status = views["operator"].query(VEHICLE, "status", 2.0)
            assert config["session"]["auth_dictionary_file"] == str(users)
            assert views["viewer"].query(VEHICLE, "config", QUERY_TIMEOUT_S) is None
            assert views["viewer"].query(VEHICLE, "status", 2.0)["vehicle"] == "alpha"
            texts = [json.dumps(config), json.dumps(status), zenoh_config_json5(views["operator"].config.session)]
            assert not any("correct horse" in t or "staple" in t for t in texts)
        finally:
            stop_grounds(views)


# -- nothing that can move the vehicle ----------------------------------------------------------

def test_vehicle_exposes_no_subscriber_and_only_status_config_queryables():
    """Over the wire: a probe's publishers on the vehicle's whole key space (and on ``**``)
    match no subscriber of the vehicle (control: they do match a subscriber of another
    session, and stop matching when it goes); the only queryables answering are status
    and config; puts and queries with payloads on command-like keys change nothing."""
    port, control_port = free_port(), free_port()
    with Vehicle(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)) as vehicle:
        control = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{control_port}",), multicast_scouting=False))
        probe = open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{control_port}"),
                                           listen=(), multicast_scouting=False))
        try:
            status = probe.declare_querier(f"{VEHICLE}/status")
            assert wait_for(lambda: status.matching_status.matching, 3.0)  # the vehicle's declarations are here
            publishers = [probe.declare_publisher(k) for k in (f"{VEHICLE}/**", "agile/**", "**")]
            sub = control.declare_subscriber(f"{VEHICLE}/command", lambda s: None)
            assert wait_for(lambda: all(p.matching_status.matching for p in publishers), 3.0)
            sub.undeclare()
            assert wait_for(lambda: not any(p.matching_status.matching for p in publishers), 3.0)
            answered = {str(r.ok.key_expr) for r in probe.get(f"{VEHICLE}/**", timeout=2.0) if r.ok is not None}
            assert answered == {f"{VEHICLE}/status", f"{VEHICLE}/config"}
            before = vehicle.telemetry.counters["queries"]
            for key in ("cmd", "command", "arm", "offboard", "setpoint", "trajectory", "mode", "config", "status"):
                probe.put(f"{VEHICLE}/{key}", b'{"arm": true}')
            for key in ("cmd", "arm", "offboard"):
                assert list(probe.get(f"{VEHICLE}/{key}", payload=b'{"arm": true}', timeout=0.3)) == []
            replies = list(probe.get(f"{VEHICLE}/config", payload=b'{"state_hz": 1}', timeout=2.0))
            assert json.loads(replies[0].ok.payload.to_bytes())["state_hz"] == 50.0
            # Only this config query reached a queryable: the gets on command keys found none.
            assert vehicle.telemetry.counters["queries"] == before + 1
            assert vehicle.telemetry.health()["state"] == "ok" and vehicle.telemetry.counters["errors"] == 0
            for entity in (*publishers, status):
                entity.undeclare()
        finally:
            probe.close()
            control.close()


def test_only_telemetry_and_ground_touch_zenoh():
    """The vehicle's Zenoh surface is links/telemetry.py (checked above over the wire); no
    other module of the vehicle's packages imports Zenoh."""
    users = set()
    for package in ("estimator", "offboard", "links", "sitl", "companion"):
        for path in (ROOT / package).rglob("*.py"):
            if re.search(r"^\s*(import zenoh|from zenoh)", path.read_text(), re.MULTILINE):
                users.add(path.relative_to(ROOT).as_posix())
    assert users == {"links/telemetry.py", "companion/ground.py"}


# -- configuration files from untrusted sources -----------------------------------------------------

def test_session_file_paths_stay_in_the_config_directory(tmp_path):
    conf = tmp_path / "site"
    (conf / "tls").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (conf / "tls" / "escape").symlink_to(tmp_path / "outside")
    table = {"tls_root_ca": "tls/ca.pem", "tls_certificate": "/etc/agile/tls/me.pem", "tls_private_key": "me.key",
             "listen": ["tls/127.0.0.1:0"]}
    out = resolve_session_files(table, conf)
    assert out == {**table, "tls_root_ca": str(conf / "tls" / "ca.pem"), "tls_private_key": str(conf / "me.key")}
    for bad, msg in (("../outside/ca.pem", r"may not contain '\.\.'"), ("tls/../../outside/ca.pem", r"'\.\.'"),
                     ("tls/escape/ca.pem", "outside")):
        with pytest.raises(ValueError, match=rf"ground.session.auth_dictionary_file': .*{msg}"):
            resolve_session_files({"auth_dictionary_file": bad}, conf, "ground.session")
    with pytest.raises(ValueError, match=r"'\.\.'"):
        SessionConfig(tls_root_ca="../ca.pem")
    assert SessionConfig(tls_root_ca="/etc/agile/../agile/ca.pem").tls_root_ca  # absolute: the operator's choice

    # Ground configuration files: each file's paths from its own directory.
    (conf / "ground.toml").write_text('[ground.session]\nconnect = ["tls/127.0.0.1:7447"]\n'
                                      'tls_root_ca = "tls/ca.pem"\n')
    (tmp_path / "override.toml").write_text('[ground]\nstale_s = 2.0\n[ground.session]\n'
                                            'tls_certificate = "me.pem"\ntls_private_key = "me.key"\n')
    g = build(GroundConfig, ground_table([conf / "ground.toml", tmp_path / "override.toml"]), "ground", "ground")
    assert g.session.tls_root_ca == str(conf / "tls" / "ca.pem") and g.stale_s == 2.0
    assert g.session.tls_certificate == str(tmp_path / "me.pem")
    (conf / "evil.toml").write_text('[ground.session]\ntls_private_key = "../../../root/.ssh/id_ed25519"\n'
                                    'tls_certificate = "c.pem"\n')
    with pytest.raises(ConfigError, match=r"evil\.toml: key 'ground.session.tls_private_key'"):
        ground_table([conf / "evil.toml"])


def test_untrusted_config_cannot_load_code_or_smuggle_zenoh_keys(tmp_path):
    """TOML only; the session table takes only SessionConfig's keys (Zenoh's
    ``plugins_loading``/``plugins`` could load shared libraries), and what goes through
    unchanged (access_control) is validated by Zenoh."""
    code = tmp_path / "code.toml"
    code.write_text("import os\nos.system('touch pwned')\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(code)
    for key, value in (("plugins_loading", {"enabled": True, "search_dirs": ["/tmp"]}),
                       ("plugins", {"evil": {"__path__": ["/tmp/libevil.so"]}}), ("adminspace", {"enabled": True})):
        with pytest.raises(ConfigError, match=f"telemetry.session.{key}': unknown key"):
            build(TelemetryConfig, {"session": {key: value}}, "t.toml", "telemetry")
    with pytest.raises(ConfigError, match="not a valid Zenoh configuration"):
        build(TelemetryConfig, {"session": {"access_control": {"enabled": True, "plugins": {}}}}, "t.toml", "telemetry")
    assert set(json.loads(zenoh_config_json5(SessionConfig(access_control={"enabled": False})))) == {
        "mode", "connect", "scouting", "transport", "access_control"}


def test_secret_files_must_be_private(pki, tmp_path):
    """A private key, password or user dictionary that group or others may read is
    refused at open (a health state of the telemetry, never an exception in its caller)."""
    key = tmp_path / "open.key"
    key.write_bytes(Path(pki.vehicle.key).read_bytes())
    key.chmod(0o644)
    password = tmp_path / "password"
    password.write_text("secret\n")
    password.chmod(0o640)
    port = free_port()
    cases = {
        "tls_private_key": SessionConfig(listen=(f"tls/127.0.0.1:{port}",), multicast_scouting=False,
                                         tls_certificate=pki.vehicle.cert, tls_private_key=str(key)),
        "auth_password_file": SessionConfig(listen=(), multicast_scouting=False, auth_user="ground",
                                            auth_password_file=str(password)),
        "auth_dictionary_file": SessionConfig(listen=(), multicast_scouting=False, auth_dictionary_file=str(password)),
    }
    for name, session in cases.items():
        with pytest.raises(zenoh.ZError, match=f"{name} .*chmod 600"):
            open_session(session)
    tel = Telemetry(TelemetryConfig(session=cases["tls_private_key"], reopen_s=0.2), dict, dict)
    tel.start()
    try:
        assert wait_for(lambda: "chmod 600" in (tel.health()["error"] or ""), 3.0), tel.health()
        assert tel.health()["state"] == "error"
    finally:
        tel.stop()
    password.chmod(0o600)
    empty = tmp_path / "empty"
    empty.write_text("\n")
    empty.chmod(0o600)
    with pytest.raises(zenoh.ZError, match="auth_password_file .*empty"):
        open_session(SessionConfig(listen=(), multicast_scouting=False, auth_user="g", auth_password_file=str(empty)))
    with pytest.raises(zenoh.ZError, match="auth_password_file .*No such file"):
        open_session(SessionConfig(listen=(), multicast_scouting=False, auth_user="g",
                                   auth_password_file=str(tmp_path / "missing")))
