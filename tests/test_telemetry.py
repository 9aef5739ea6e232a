"""Zenoh telemetry and the ground-station view, over loopback only (tcp/127.0.0.1, no
multicast scouting), each test bounded in time."""
from __future__ import annotations

import io
import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion.config import ConfigError, build, load_toml
from companion.ground import GroundConfig, GroundView, health_summary, render_table, run_ground
from links.telemetry import (
    SessionConfig, Telemetry, TelemetryConfig, encode, zenoh_config_json5,
)
from companion.loopback import free_tcp_port as free_port
from conftest import wait_for

ROOT = Path(__file__).resolve().parents[1]


def loopback(**kw) -> SessionConfig:
    return SessionConfig(multicast_scouting=False, **{"listen": ("tcp/127.0.0.1:0",), **kw})


# -- configuration ---------------------------------------------------------------------------

def test_session_config_to_zenoh_json5():
    default = json.loads(zenoh_config_json5(SessionConfig()))
    assert default["mode"] == "peer" and "listen" not in default  # Zenoh's default listener
    assert default["scouting"]["multicast"]["enabled"] is True
    assert "tls" not in default["transport"]["link"]

    acl = {"enabled": True, "default_permission": "deny",
           "rules": [{"id": "r", "permission": "allow", "messages": ["put"], "key_exprs": ["agile/**"]}],
           "subjects": [{"id": "s", "cert_common_names": ["ground"]}],
           "policies": [{"rules": ["r"], "subjects": ["s"]}]}
    s = SessionConfig(mode="client", listen=("tls/127.0.0.1:7447",), connect=("tls/10.0.0.1:7447",),
                      multicast_scouting=False, lease_ms=1500, tls_root_ca="/ca.pem",
                      tls_certificate="/me.pem", tls_private_key="/me.key", tls_mutual=True,
                      protocols=("tls",), access_control=acl)
    text = zenoh_config_json5(s)
    d = json.loads(text)
    assert d["mode"] == "client"
    assert d["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert d["connect"]["endpoints"] == ["tls/10.0.0.1:7447"]
    assert d["scouting"]["multicast"]["enabled"] is False
    link = d["transport"]["link"]
    assert link["tx"]["lease"] == 1500 and link["protocols"] == ["tls"]
    assert link["tls"] == {"root_ca_certificate": "/ca.pem", "listen_certificate": "/me.pem",
                           "listen_private_key": "/me.key", "connect_certificate": "/me.pem",
                           "connect_private_key": "/me.key", "enable_mtls": True,
                           "verify_name_on_connect": True}
    assert d["access_control"] == acl
    # Zenoh itself reads it back with the same values (keys exist, types right).
    z = zenoh.Config.from_json5(text)
    assert json.loads(z.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(z.get_json("transport/link/tls/root_ca_certificate")) == "/ca.pem"
    assert json.loads(z.get_json("transport/link/tx/lease")) == 1500
    assert json.loads(z.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(z.get_json("access_control/enabled")) is True

    # listen: absent keeps Zenoh's default listener, empty opens none.
    assert json.loads(zenoh_config_json5(SessionConfig(listen=())))["listen"] == {"endpoints": []}

    # Credentials: the password only when given (open_session reads it from its file).
    auth = SessionConfig(auth_user="ground", auth_password_file="/pw", auth_dictionary_file="/users.txt")
    assert json.loads(zenoh_config_json5(auth))["transport"]["auth"] == {"usrpwd": {"dictionary_file": "/users.txt"}}
    z = zenoh.Config.from_json5(zenoh_config_json5(auth, password="s3cret"))
    assert json.loads(z.get_json("transport/auth/usrpwd")) == {
        "user": "ground", "password": "s3cret", "dictionary_file": "/users.txt"}


@pytest.mark.parametrize("kw, msg", [
    ({"tls_certificate": "/c.pem"}, "go together"),
    ({"tls_mutual": True, "tls_certificate": "/c.pem", "tls_private_key": "/k.pem"}, "tls_mutual"),
    ({"listen": ("tls/127.0.0.1:7447",)}, "tls/ listen"),
    ({"connect": ("bogus",)}, "not a valid Zenoh configuration"),
    ({"access_control": {"nonsense": 1}}, "not a valid Zenoh configuration"),
    ({"auth_user": "ground"}, "auth_user and auth_password_file"),
    ({"auth_dictionary_file": "keys/../../users.txt"}, "may not contain"),
])
def test_session_config_rejects(kw, msg):
    with pytest.raises(ValueError, match=msg):
        SessionConfig(**kw)


def test_config_tables_and_example_file():
    with pytest.raises(ConfigError, match="telemetry.session.mode"):
        build(TelemetryConfig, {"session": {"mode": "server"}}, "t.toml", "telemetry")
    with pytest.raises(ConfigError, match="state_hz"):
        build(TelemetryConfig, {"state_hz": 0.0}, "t.toml", "telemetry")
    with pytest.raises(ConfigError, match="wildcards"):
        build(TelemetryConfig, {"prefix": "agile/*"}, "t.toml", "telemetry")
    assert TelemetryConfig(vehicle_id="v7").key_prefix == "agile/v7"
    example = load_toml(ROOT / "config" / "telemetry.example.toml")
    tel = build(TelemetryConfig, example["telemetry"], "example", "telemetry")
    ground = build(GroundConfig, example["ground"], "example", "ground")
    assert tel.session.tls_mutual and tel.session.access_control["enabled"]
    assert ground.pattern == "agile/*" and ground.session.connect


# -- caller side -------------------------------------------------------------------------------

def test_rate_limits_and_events_never_decimated():
    now = [0.0]
    tel = Telemetry(TelemetryConfig(state_hz=50.0, health_hz=2.0, queue_size=10000),
                    dict, dict, clock=lambda: now[0])
    for i in range(400):  # 1 s of a 400 Hz loop
        now[0] = i / 400.0
        tel.publish("state", {"t": now[0]})
        tel.publish("health", {})
        tel.publish("events", {"i": i})
    h = tel.health()
    assert h["queued"] == 50 + 2 + 400
    assert h["decimated"] == (400 - 50) + (400 - 2)
    with pytest.raises(ValueError, match="unknown telemetry topic"):
        tel.publish("command", {})


def test_publish_never_blocks_and_queue_stays_bounded():
    n, size = 20000, 64
    # No worker at all (never started: as good as a dead one).
    tel = Telemetry(TelemetryConfig(queue_size=size), dict, dict)
    t0 = time.perf_counter()
    for i in range(n):
        tel.publish("events", {"i": i})
    assert time.perf_counter() - t0 < 2.0  # generous: ~1 us each on this machine kind
    assert tel.health()["queued"] == size and tel.counters["dropped"] == n - size

    # A session that cannot open (client mode, no router there): a health state, not a crash.
    cfg = TelemetryConfig(queue_size=size, reopen_s=0.2, session=SessionConfig(
        mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",), multicast_scouting=False))
    tel = Telemetry(cfg, dict, dict)
    tel.start()
    assert wait_for(lambda: tel.health()["state"] == "error", 5.0)
    assert "cannot open Zenoh session" in tel.health()["error"]
    t0 = time.perf_counter()
    for i in range(n):
        tel.publish("events", {"i": i})
    assert time.perf_counter() - t0 < 2.0
    assert tel.health()["queued"] <= size
    t0 = time.monotonic()
    tel.stop()
    assert time.monotonic() - t0 < cfg.stop_timeout_s + 0.5
    assert not tel.wait_ready(0.0)


def test_publishes_without_subscriber_and_stops_in_bounded_time():
    tel = Telemetry(TelemetryConfig(vehicle_id="lonely", session=loopback()), dict, dict)
    tel.start()
    assert tel.wait_ready(5.0), tel.health()
    for i in range(20):
        tel.publish("events", {"i": i, "a": np.arange(3.0)})
    assert wait_for(lambda: tel.counters["published"] == 20, 2.0), tel.counters
    t0 = time.monotonic()
    tel.stop()
    assert time.monotonic() - t0 < 1.0
    h = tel.health()
    assert h["state"] == "stopped" and h["errors"] == 0


def test_encoding_numpy_and_covariance_shape():
    cov = np.diag(np.arange(1.0, 16.0))
    state = {"t": 1.5, "p": np.array([1.0, 2.0, 3.0]), "q": np.array([1.0, 0, 0, 0]),
             "covariance": cov, "n": np.int64(3), "bad": math.nan}
    diag = Telemetry(TelemetryConfig(state_covariance="diag"), dict, dict)._shape("state", state)
    full = Telemetry(TelemetryConfig(state_covariance="full"), dict, dict)._shape("state", state)
    d, f = json.loads(encode(diag)), json.loads(encode(full))
    assert d["covariance"] == list(range(1, 16)) and np.array(f["covariance"]).shape == (15, 15)
    assert d["p"] == [1.0, 2.0, 3.0] and d["n"] == 3 and math.isnan(d["bad"])
    with pytest.raises(TypeError):
        encode({"x": object()})


def test_health_summary():
    assert health_summary(None) == "-"
    assert health_summary({"gnss": {"state": "ok"}, "fc": {"state": "ok"}}) == "ok"
    assert health_summary({"gnss": {"state": "stale"}, "fc": {"state": "ok"}, "x": 3}) == "gnss:stale"


# -- vehicles in other processes ------------------------------------------------------------

VEHICLE = r"""
import dataclasses, signal, sys, time
import numpy as np
from links.telemetry import SessionConfig, Telemetry, TelemetryConfig

port, vid = int(sys.argv[1]), sys.argv[2]
cfg = TelemetryConfig(vehicle_id=vid, state_hz=50.0, health_hz=2.0, timing_hz=2.0, session=SessionConfig(
    listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False, lease_ms=1000))
tel = None
tel = Telemetry(cfg, lambda: {"vehicle": vid, "telemetry": tel.health()}, lambda: dataclasses.asdict(cfg))
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
tel.start()
assert tel.wait_ready(10.0), tel.health()
print("ready", flush=True)
t0 = time.monotonic()
i = 0
while not stop:  # a 100 Hz control loop; telemetry decimates state to 50 Hz
    t = time.monotonic() - t0
    tel.publish("state", {"t": t, "p": np.array([0.1 * t, 0.0, 1.0]), "v": np.array([0.1, 0.0, 0.0]),
                          "q": np.array([1.0, 0.0, 0.0, 0.0]), "covariance": 0.01 * np.eye(15), "health": "ok"})
    tel.publish("health", {"gnss": {"state": "ok"}, "fc": {"state": "ok"}})
    tel.publish("timing", {"latency_ms_median": 1.5})
    if i % 25 == 0:
        tel.publish("events", {"kind": "tick", "i": i})
    i += 1
    time.sleep(0.01)
tel.stop()  # clean stop: the liveliness token is undeclared while the process lives on
print("stopped", flush=True)
time.sleep(60)
"""


def spawn_vehicle(port: int, vid: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", VEHICLE, str(port), vid], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    return proc.stdout.readline().strip() if ready else ""


def test_ground_sees_remote_vehicles_rate_queries_and_departures():
    ports = {"v1": free_port(), "v2": free_port()}
    procs = {vid: spawn_vehicle(port, vid) for vid, port in ports.items()}
    view = None
    try:
        for vid, proc in procs.items():
            line = read_line(proc, 15.0)
            assert line == "ready", f"{vid}: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"
        gcfg = GroundConfig(rate_window_s=2.0, session=loopback(
            connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports.values()), lease_ms=1000))
        view = GroundView(gcfg)
        view.start()
        assert wait_for(lambda: all((v := view.vehicle(f"agile/{vid}")) is not None and v.alive
                                    and v.state_count > 0 for vid in ports), 5.0), view.rows()

        # State at the configured 50 Hz (the vehicle loop runs at 100 Hz), measured over 2 s.
        n0, t0 = view.vehicle("agile/v1").state_count, time.monotonic()
        time.sleep(2.0)
        n1, t1 = view.vehicle("agile/v1").state_count, time.monotonic()
        rate = (n1 - n0) / (t1 - t0)
        assert 30.0 <= rate <= 70.0, rate
        rows = {r["vehicle"]: r for r in view.rows()}
        r1 = rows["agile/v1"]
        assert 30.0 <= r1["rate_hz"] <= 70.0 and r1["alive"] and not r1["stale"]
        assert r1["health"] == "ok" and r1["latency_ms"] == 1.5
        assert r1["speed_mps"] == pytest.approx(0.1) and r1["position"][2] == 1.0
        assert r1["last_event"]["kind"] == "tick" and r1["bad_payloads"] == 0
        assert "agile/v2" in render_table(view.rows())

        # The queryables answer with the providers' JSON.
        status = view.query("agile/v1", "status", timeout_s=2.0)
        assert status["vehicle"] == "v1" and status["telemetry"]["decimated"] > 0
        assert status["telemetry"]["state"] == "ok"
        config = view.query("agile/v2", "config", timeout_s=2.0)
        assert config["vehicle_id"] == "v2" and config["state_hz"] == 50.0
        assert view.query("agile/nobody", "status", timeout_s=0.2) is None

        # The JSON-lines view of the same network.
        out = io.StringIO()
        assert run_ground(gcfg, duration_s=0.6, as_json=True, out=out) == 0
        lines = [json.loads(x) for x in out.getvalue().splitlines()]
        assert {x["vehicle"] for x in lines if "position" in x} == {"agile/v1", "agile/v2"}

        # Clean stop: the token is undeclared (DELETE) while the process still runs.
        t_stop = time.monotonic()
        procs["v1"].send_signal(signal.SIGTERM)
        assert read_line(procs["v1"], 5.0) == "stopped"
        assert wait_for(lambda: not view.vehicle("agile/v1").alive, 3.0)
        assert procs["v1"].poll() is None
        clean_s = time.monotonic() - t_stop

        # A frozen vehicle (SIGSTOP: the TCP link stays open, nothing is sent) is gone once
        # the 1 s lease expires; when it resumes, the ground's connect retry brings it back.
        t_freeze = time.monotonic()
        procs["v2"].send_signal(signal.SIGSTOP)
        assert wait_for(lambda: not view.vehicle("agile/v2").alive, 4.0)
        lease_s = time.monotonic() - t_freeze
        procs["v2"].send_signal(signal.SIGCONT)
        assert wait_for(lambda: view.vehicle("agile/v2").alive, 6.0)

        # SIGKILL: no undeclaration; the kernel closes the link.
        t_kill = time.monotonic()
        procs["v2"].kill()
        assert wait_for(lambda: not view.vehicle("agile/v2").alive, 3.0)
        kill_s = time.monotonic() - t_kill
        print(f"state {rate:.1f} Hz, departure after clean stop {clean_s:.3f} s, frozen {lease_s:.3f} s, "
              f"SIGKILL {kill_s:.3f} s")
    finally:
        if view is not None:
            view.stop()
        for proc in procs.values():
            proc.kill()
            proc.wait(5.0)
            proc.stdout.close()
            proc.stderr.close()


def test_ground_reports_a_session_that_cannot_open(capsys):
    cfg = GroundConfig(session=SessionConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",),
                                             multicast_scouting=False))
    assert run_ground(cfg, duration_s=0.1, out=io.StringIO()) == 1
    assert "cannot open the Zenoh session" in capsys.readouterr().err


# -- discovery: scouting, nothing found, one id answered twice ---------------------------------

def test_ground_finds_a_vehicle_by_scouting_without_connect():
    """No ``connect``: Zenoh's multicast scouting finds the vehicle (unique id, so other
    sessions on this machine cannot answer the pattern)."""
    vid = f"scout{os.getpid()}"
    tel = Telemetry(TelemetryConfig(vehicle_id=vid, session=SessionConfig(listen=("tcp/127.0.0.1:0",))), dict, dict)
    tel.start()
    try:
        assert tel.wait_ready(10.0), tel.health()
        out, err = io.StringIO(), io.StringIO()
        cfg = GroundConfig(pattern=f"agile/{vid}", discover_timeout_s=2.0, session=SessionConfig(listen=()))
        assert run_ground(cfg, duration_s=0.3, as_json=True, out=out, err=err) == 0
        lines = [json.loads(x) for x in out.getvalue().splitlines()]
        assert any(x.get("vehicle") == f"agile/{vid}" and x["alive"] for x in lines), lines
        assert "no vehicle found" not in err.getvalue()
    finally:
        tel.stop()


def test_ground_says_when_it_finds_no_vehicle():
    out, err = io.StringIO(), io.StringIO()
    cfg = GroundConfig(pattern=f"agile/nobody{os.getpid()}", discover_timeout_s=0.2, refresh_hz=10.0,
                       session=loopback(connect=(f"tcp/127.0.0.1:{free_port()}",)))
    assert run_ground(cfg, duration_s=0.35, as_json=True, out=out, err=err) == 0
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"companion ground: no vehicle found on agile/nobody{os.getpid()} "
                                                   "within 0.2 s (multicast scouting off; connect: tcp/127.0.0.1:")
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    assert len(rows) >= 2 and all(set(r) == {"ground_t", "vehicles"} and r["vehicles"] == [] for r in rows)
    # The table says it too, as an empty table.
    out = io.StringIO()
    assert run_ground(cfg, duration_s=0.05, out=out, err=io.StringIO()) == 0
    assert out.getvalue().strip().startswith("vehicle")


def test_ground_reports_two_vehicles_under_one_id():
    ports = [free_port(), free_port()]
    tels = [Telemetry(TelemetryConfig(vehicle_id="twin", session=loopback(listen=(f"tcp/127.0.0.1:{p}",))), dict, dict)
            for p in ports]
    single = Telemetry(TelemetryConfig(vehicle_id="solo", session=loopback(connect=(f"tcp/127.0.0.1:{ports[0]}",))),
                       dict, dict)
    try:
        for tel in tels + [single]:
            tel.start()
            assert tel.wait_ready(10.0), tel.health()
        cfg = GroundConfig(session=loopback(listen=(), connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports)))
        out, err = io.StringIO(), io.StringIO()
        assert run_ground(cfg, duration_s=0.3, as_json=True, out=out, err=err) == 0
        assert "companion ground: 2 sessions answer as agile/twin: two vehicles share one id" in err.getvalue()
        assert "agile/solo" not in err.getvalue()
        rows = {x["vehicle"]: x for x in map(json.loads, out.getvalue().splitlines()) if "vehicle" in x}
        assert rows["agile/twin"]["instances"] == 2 and rows["agile/solo"]["instances"] == 1
        assert "agile/twin x2!" in render_table(list(rows.values()))
        # Said once, not at every check.
        view = GroundView(GroundConfig(instances_check_s=0.1, session=cfg.session))
        view.start()
        try:
            assert view.check_instances() == [("agile/twin", 2)]
            time.sleep(0.15)
            assert view.check_instances() == [] and view.vehicle("agile/twin").instances == 2
        finally:
            view.stop()
    finally:
        for tel in tels + [single]:
            tel.stop()
