"""The ground's Foxglove bridge, over loopback only: the vehicle's own Telemetry publisher in
this process, the ground's Zenoh view feeding the bridge, and a WebSocket client speaking the
Foxglove WebSocket protocol (subscribe, binary message frames, protobuf decoded here)."""
from __future__ import annotations

import contextlib
import io
import json
import socket
from pathlib import Path
import statistics
import struct
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")

from companion.foxglove_bridge import (  # noqa: E402
    CHANNELS, FoxgloveBridge, FoxgloveConfig, body_frame, ellipsoid, event_level, parse_endpoint, position_block,
)
from companion.foxglove_bridge import topic as topic_of  # noqa: E402
from companion.ground import GroundConfig, run_ground, serve_foxglove  # noqa: E402
from estimator import quaternion  # noqa: E402
from links.telemetry import SessionConfig, Telemetry, TelemetryConfig  # noqa: E402
from companion.loopback import free_tcp_port as free_port  # noqa: E402
from conftest import wait_for  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"
ROOT = Path(__file__).resolve().parents[1]


# -- a minimal protobuf reader (wire format only: varint, fixed64, length-delimited) -----------

def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def protobuf_fields(buf: bytes) -> dict[int, list]:
    """Field number → values (ints, floats for fixed64 doubles, bytes for length-delimited)."""
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = struct.unpack_from("<d", buf, i)[0], i + 8
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i:i + n], i + n
        elif wire == 5:
            value, i = struct.unpack_from("<f", buf, i)[0], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(number, []).append(value)
    return out


def decode_pose_in_frame(buf: bytes) -> dict:
    """foxglove.PoseInFrame: timestamp = 1, frame_id = 2, pose = 3 {position = 1 {x, y, z},
    orientation = 2 {x, y, z, w}}; proto3 leaves zeros out."""
    f = protobuf_fields(buf)
    pose = protobuf_fields(f.get(3, [b""])[0])
    pos = protobuf_fields(pose.get(1, [b""])[0])
    ori = protobuf_fields(pose.get(2, [b""])[0])
    stamp = protobuf_fields(f.get(1, [b""])[0])
    return {"frame_id": f.get(2, [b""])[0].decode(),
            "p": [pos.get(k, [0.0])[0] for k in (1, 2, 3)],
            "q_xyzw": [ori.get(k, [0.0])[0] for k in (1, 2, 3, 4)],
            "sec": stamp.get(1, [0])[0]}


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol: channels from ``advertise``,
    ``subscribe`` by topic, binary ``MessageData`` frames (opcode 1, u32 subscription id,
    u64 log time ns, payload)."""

    def __init__(self, port: int) -> None:
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(websockets_sync.connect(
            f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5.0, close_timeout=0.5))
        self.channels: dict[str, dict] = {}
        self._subs: dict[int, str] = {}

    def close(self) -> None:
        self._stack.close()

    def _handle_text(self, text: str) -> None:
        msg = json.loads(text)
        if msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    def wait_channels(self, topics: set[str], timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while not topics <= set(self.channels):
            remaining = t_end - time.monotonic()
            assert remaining > 0, f"not advertised: {topics - set(self.channels)}; have {sorted(self.channels)}"
            try:
                frame = self.ws.recv(timeout=remaining)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                self._handle_text(frame)

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self._subs) + 1
            self._subs[sub_id] = topic
            subs.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, timeout_s: float):
        """(topic, log time ns, payload) of binary frames until ``timeout_s`` has passed."""
        t_end = time.monotonic() + timeout_s
        while (remaining := t_end - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=remaining)
            except TimeoutError:
                return
            if isinstance(frame, str):
                self._handle_text(frame)
            elif frame[0] == 1:
                sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
                yield self._subs[sub_id], log_ns, frame[13:]


# -- pure parts ---------------------------------------------------------------------------------

def test_parse_endpoint():
    assert parse_endpoint("8765") == ("127.0.0.1", 8765)
    assert parse_endpoint("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_endpoint("[::1]:9000") == ("::1", 9000)
    assert parse_endpoint(":9000") == ("127.0.0.1", 9000)
    for bad in ("", "host:", "x:70000", ":abc", "-1"):
        with pytest.raises(ValueError, match="PORT"):
            parse_endpoint(bad)


def test_covariance_ellipsoid_follows_the_position_block():
    # A position covariance with principal axes rotated 30 deg about z: the ellipsoid's
    # diameters are 2 * scale * sigma along those axes, its rotation maps x to the major axis.
    R = quaternion.to_matrix(quaternion.from_euler(np.array([0.0, 0.0, np.radians(30.0)])))
    sig = np.array([0.5, 0.2, 0.1])
    cov15 = np.eye(15)
    cov15[:3, :3] = R @ np.diag(sig ** 2) @ R.T
    block = position_block({"covariance": cov15.tolist()})
    np.testing.assert_allclose(block, cov15[:3, :3])
    size, q = ellipsoid(block, 2.0)
    Rq = quaternion.to_matrix(q)
    order = np.argsort(size)[::-1]
    np.testing.assert_allclose(size[order], 4.0 * sig, rtol=1e-9)
    assert abs(abs(Rq[:, order[0]] @ R[:, 0]) - 1.0) < 1e-9  # major axis along the rotated x
    assert np.linalg.det(Rq) == pytest.approx(1.0)
    # The service's diagonal form, and malformed input.
    np.testing.assert_allclose(position_block({"covariance_diag": [1.0, 4.0, 9.0] + [0.0] * 12}), np.diag([1, 4, 9]))
    assert position_block({"covariance": "x"}) is None and position_block({}) is None
    assert position_block({"covariance": [[1.0, 2.0]]}) is None
    assert ellipsoid(np.full((3, 3), np.nan), 1.0) is None
    assert event_level("failsafe") == "Warning" and event_level("phase") == "Info"


def test_shipped_layout_uses_the_bridge_topics():
    """config/foxglove/layout.json: a 3D panel following the vehicle, plots, a log panel, and
    every topic it names is one the bridge serves for the default vehicle id."""
    from companion.config import load_toml

    layout = json.loads((ROOT / "config" / "foxglove" / "layout.json").read_text())
    vid = load_toml(ROOT / "config" / "companion.toml")["telemetry"]["vehicle_id"]
    vehicle = f"agile/{vid}"
    served = {topic_of(vehicle, name) for name in CHANNELS} | {"/tf"}
    panels = layout["configById"]
    kinds = {key.split("!")[0] for key in panels}
    assert {"3D", "Plot", "RosOut"} <= kinds
    named = set()
    for key, cfg in panels.items():
        named |= set(cfg.get("topics", {}))
        named |= {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        named |= {cfg[k] for k in ("topicToRender", "topicPath") if k in cfg}
        if key.startswith("3D"):
            assert cfg["followTf"] == body_frame(vehicle)
    assert named and named <= served, named - served

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(layout["layout"])) == sorted(panels)


# -- over the network ---------------------------------------------------------------------------

def vehicle_state(i: int) -> dict:
    yaw = 0.01 * i
    return {"t": 0.02 * i, "p": np.array([0.1 * i, -0.05 * i, 1.0 + 0.001 * i]), "v": np.array([0.1, -0.05, 0.0]),
            "q": np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]),
            "covariance_diag": np.array([0.01, 0.02, 0.03] + [0.1] * 12), "phase": "track"}


@pytest.fixture
def vehicle_and_ground():
    """A vehicle (the project's Telemetry) listening on loopback, and the ground's Foxglove
    bridge connected to it on a free port (``serve_foxglove``, as ``companion sitl --foxglove``)."""
    port = free_port()
    tel = Telemetry(TelemetryConfig(vehicle_id="v1", state_hz=1000.0, setpoint_hz=1000.0, session=SessionConfig(
        listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)), dict, dict)
    tel.start()
    assert tel.wait_ready(10.0), tel.health()
    err = io.StringIO()
    ground = serve_foxglove(GroundConfig(session=SessionConfig(
        listen=(), connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)), FoxgloveConfig(port=0), err)
    assert ground is not None, err.getvalue()
    try:
        yield tel, ground.view, ground.bridge
    finally:
        ground.stop()
        tel.stop()
    assert f"Foxglove WebSocket on ws://127.0.0.1:{ground.bridge.port}" in err.getvalue()
    assert '"errors": 0' in err.getvalue()


def test_a_port_in_use_is_an_error_not_a_crash():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        err = io.StringIO()
        cfg = GroundConfig(session=SessionConfig(listen=(), multicast_scouting=False))
        assert run_ground(cfg, duration_s=0.1, out=io.StringIO(), err=err,
                          foxglove=FoxgloveConfig(port=s.getsockname()[1])) == 1
        assert "cannot start the Foxglove server on 127.0.0.1:" in err.getvalue()


def test_viewer_decodes_the_published_pose(vehicle_and_ground):
    tel, view, bridge = vehicle_and_ground
    client = FoxgloveClient(bridge.port)
    try:
        # Channels are made on the first payload of their kind.
        i = 0
        t_end = time.monotonic() + 5.0
        wanted = {"/agile/v1/pose", "/tf", "/agile/v1/scene", "/agile/v1/events", "/agile/v1/setpoint",
                  "/agile/v1/state"}
        while not wanted <= set(client.channels) and time.monotonic() < t_end:
            tel.publish("state", vehicle_state(i))
            tel.publish("setpoint", {"t": 0.0, "body_rates": np.zeros(3), "thrust_normalized": 0.5, "source": "mpc"})
            if i % 20 == 0:  # until the ground's subscription has reached the vehicle
                tel.publish("events", {"t": 0.0, "kind": "phase", "reason": "test"})
            i += 1
            list(client.messages(0.01))  # reads advertisements
        client.wait_channels(wanted, 1.0)
        schemas = {t: (c["encoding"], c.get("schemaName")) for t, c in client.channels.items()}
        assert schemas["/agile/v1/pose"] == ("protobuf", "foxglove.PoseInFrame")
        assert schemas["/tf"] == ("protobuf", "foxglove.FrameTransform")
        assert schemas["/agile/v1/scene"] == ("protobuf", "foxglove.SceneUpdate")
        assert schemas["/agile/v1/events"] == ("protobuf", "foxglove.Log")
        assert schemas["/agile/v1/setpoint"][0] == "json"

        client.subscribe(["/agile/v1/pose", "/agile/v1/state", "/agile/v1/scene"])
        time.sleep(0.2)  # the subscription reaches the server before the poses we check
        sent = {}
        for k in range(i, i + 50):
            s = vehicle_state(k)
            sent[round(float(s["p"][0]), 6)] = s
            tel.publish("state", s)
            time.sleep(0.005)
        poses, states, scenes = [], [], 0
        for topic, log_ns, payload in client.messages(2.0):
            if topic == "/agile/v1/pose":
                poses.append((log_ns, decode_pose_in_frame(payload)))
            elif topic == "/agile/v1/state":
                states.append(json.loads(payload))
            else:
                scenes += 1
            if poses and round(poses[-1][1]["p"][0], 6) == max(sent):
                break  # the last one published
        assert poses, bridge.health()
        matched = 0
        for log_ns, pose in poses:
            assert pose["frame_id"] == "world"
            s = sent.get(round(pose["p"][0], 6))
            if s is None:
                continue  # one published before the subscription
            matched += 1
            np.testing.assert_allclose(pose["p"], s["p"], atol=1e-12)
            np.testing.assert_allclose(pose["q_xyzw"], [*s["q"][1:], s["q"][0]], atol=1e-12)
            assert abs(pose["sec"] - time.time()) < 60 and abs(log_ns / 1e9 - time.time()) < 60
        assert matched >= 10, (matched, len(poses))
        assert states and states[-1]["phase"] == "track" and scenes > 0

        # Events as foxglove.Log: timestamp = 1, level = 2 (3 = Warning), message = 3, name = 4.
        client.subscribe(["/agile/v1/events"])
        time.sleep(0.2)
        tel.publish("events", {"t": 1.0, "kind": "failsafe", "reason": "IMU stale", "action": "land"})
        logs = next(([protobuf_fields(p)] for topic, _, p in client.messages(2.0) if topic == "/agile/v1/events"), [])
        assert logs, bridge.health()
        assert logs[0][2] == [3] and logs[0][4] == [b"agile/v1"]
        assert logs[0][3][0].decode().startswith("failsafe {") and b'"reason":"IMU stale"' in logs[0][3][0]

        # The scene: foxglove.SceneUpdate entities = 2; SceneEntity id = 3, spheres = 9, lines = 11;
        # SpherePrimitive size = 2. The 2-sigma ellipsoid of variances 0.01/0.02/0.03 m^2, and
        # reference / horizon line strips when the state carries them.
        s = vehicle_state(i + 100)
        s["reference"] = [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 1.0, 1.0]]
        s["horizon"] = [[0.0, 0.0, 1.0], [0.5, 0.1, 1.0]]
        ids = set()
        t_end = time.monotonic() + 3.0
        while not {"reference", "horizon"} <= ids and time.monotonic() < t_end:
            tel.publish("state", s)
            for topic, _, payload in client.messages(0.05):
                if topic != "/agile/v1/scene":
                    continue
                for raw in protobuf_fields(payload).get(2, []):
                    entity = protobuf_fields(raw)
                    ids.add(entity[3][0].decode())
                    if entity[3][0] == b"covariance":
                        size = protobuf_fields(protobuf_fields(entity[9][0])[2][0])
                        np.testing.assert_allclose([size[k][0] for k in (1, 2, 3)],
                                                   4.0 * np.sqrt([0.01, 0.02, 0.03]), rtol=1e-12)
                    if entity[3][0] == b"reference":
                        assert len(protobuf_fields(entity[11][0])[5]) == 3  # LinePrimitive points = 5
        assert {"vehicle", "covariance", "reference", "horizon"} <= ids, ids

        h = bridge.health()
        assert h["errors"] == 0 and h["bad"] == 0 and h["published"] >= matched
        print(f"bridge CPU {h['publish_cpu_us_median']:.1f} us median per payload (viewer subscribed to "
              f"pose, state, scene), {h['published']} payloads")
    finally:
        client.close()


def test_a_viewer_that_never_reads_blocks_nothing():
    """A client subscribed to everything that never reads: the bridge keeps converting at
    full speed, submit stays a deque append, and a second client still gets the last pose."""
    idle = FoxgloveBridge(FoxgloveConfig(port=0, queue_size=1000))  # the cost when nobody watches
    idle.start()
    try:
        for k in range(500):
            idle.submit("agile/v1", "state", vehicle_state(k))
        assert wait_for(lambda: idle.health()["published"] == 500, 10.0), idle.health()
        idle_us = idle.health()["publish_cpu_us_median"]
    finally:
        idle.stop()
    bridge = FoxgloveBridge(FoxgloveConfig(port=0, client_backlog=16, queue_size=256))
    bridge.start()
    stuck = reader = None
    try:
        bridge.submit("agile/v1", "state", vehicle_state(0))
        bridge.submit("agile/v1", "events", {"t": 0.0, "kind": "start"})
        bridge.submit("agile/v1", "state", {"t": 0.0, "p": "not a vector", "q": [1, 0, 0, 0]})
        stuck, reader = FoxgloveClient(bridge.port), FoxgloveClient(bridge.port)
        topics = ["/agile/v1/pose", "/tf", "/agile/v1/scene", "/agile/v1/state", "/agile/v1/events"]
        for c in (stuck, reader):
            c.wait_channels(set(topics), 5.0)
        stuck.subscribe(topics)
        reader.subscribe(["/agile/v1/pose"])
        time.sleep(0.2)
        # The trail grows with every state: scene updates of up to 600 points (~20 kB) fill
        # the stuck client's socket buffers within the first few hundred.
        costs = []
        n = 3000
        for k in range(1, n + 1):
            t0 = time.perf_counter_ns()
            bridge.submit("agile/v1", "state", vehicle_state(k))
            costs.append(time.perf_counter_ns() - t0)
            if k % 100 == 0:
                time.sleep(0.002)
        assert wait_for(lambda: (h := bridge.health())["published"] + h["bad"] + h["dropped"] == h["submitted"]
                        and h["queued"] == 0, 30.0), bridge.health()
        h = bridge.health()
        assert h["bad"] == 1 and h["errors"] == 0
        last_x = vehicle_state(n)["p"][0]
        got = []
        for topic, _, p in reader.messages(5.0):
            got.append(decode_pose_in_frame(p)["p"][0])
            if got[-1] == pytest.approx(last_x):
                break
        assert got and got[-1] == pytest.approx(last_x), (got[-3:], last_x)
        print(f"submit {statistics.median(costs) / 1e3:.2f} us median; bridge CPU per state payload (median) "
              f"{idle_us:.1f} us without a viewer, {h['publish_cpu_us_median']:.1f} us with a stuck one subscribed "
              f"to everything; dropped {h['dropped']} of {h['submitted']} in the queue")
    finally:
        for c in (stuck, reader):
            if c is not None:
                c.close()
        bridge.stop()
