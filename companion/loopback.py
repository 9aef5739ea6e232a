"""``companion sitl``: the loopback flight — the virtual vehicle and the service as two
processes on their real links (MAVLink over UDP, NMEA and magnetometer lines over
pseudo-terminals, Zenoh telemetry), in real time.

The orchestrator picks free ports and a run directory, writes the service's configuration
overlay (where the vehicle's ports and ptys are), starts the vehicle, then the service,
waits for the service to finish its flight, stops the vehicle, and scores the run from
what the two processes left behind: the vehicle's truth log, the service's recording
(estimates) and its exit summary (trajectory start time, latency, events). Both processes
stamp with CLOCK_MONOTONIC, which Linux shares across processes, so their times compare
directly.
"""
from __future__ import annotations

import ctypes
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.metrics import pose_errors
from sitl.process import stop_process

from .recording import EstimateRecord, read_recording


@dataclass(frozen=True)
class LoopbackRun:
    """Where one loopback flight keeps its files."""

    directory: Path

    @property
    def truth(self) -> Path:
        return self.directory / "truth.npz"

    @property
    def recording(self) -> Path:
        return self.directory / "flight.mcap"

    @property
    def summary(self) -> Path:
        return self.directory / "service.json"

    @property
    def service_config(self) -> Path:
        return self.directory / "service.toml"

    @property
    def vehicle_config(self) -> Path:
        return self.directory / "vehicle.toml"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _interp_rows(t_query: np.ndarray, t: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, rows[:, j]) for j in range(rows.shape[1])], axis=1)


def _interp_quat(t_query: np.ndarray, t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Normalised linear interpolation of (N, 4) quaternions with signs made continuous;
    at 100 Hz truth the chord error is far below the attitude errors scored."""
    q = q.copy()
    flip = np.cumsum(np.r_[0, np.sum(q[1:] * q[:-1], axis=1) < 0]) % 2 == 1
    q[flip] *= -1
    out = _interp_rows(t_query, t, q)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def score(trajectory, truth: dict, t0: float | None, estimates: list[EstimateRecord]) -> dict:
    """Tracking (truth vs reference over [0, duration] from the service's start ``t0``) and
    estimation (recorded estimates vs truth) with the DESIGN.md keys."""
    out: dict = {"completed": False}
    t, p, q = truth["t"], truth["p"], truth["q"]
    if t0 is not None:
        tau = t - t0
        inside = (tau >= 0.0) & (tau <= trajectory.duration)
        out["completed"] = bool(inside.any() and tau[inside][-1] >= trajectory.duration - 0.05)
        if inside.any():
            ref = trajectory.sample(tau[inside])
            out.update(pose_errors(p[inside], q[inside], ref.p, ref.q, "tracking"))
    if estimates:
        te = np.array([e.t for e in estimates])
        ok = (te >= t[0]) & (te <= t[-1])
        if t0 is not None:
            ok &= (te >= t0) & (te <= t0 + trajectory.duration)
        if ok.any():
            ep = np.array([e.p for e in estimates])[ok]
            eq = np.array([e.q for e in estimates])[ok]
            out.update(pose_errors(ep, eq, _interp_rows(te[ok], t, p), _interp_quat(te[ok], t, q), "estimation"))
    return out


def load_estimates(path: Path) -> list[EstimateRecord]:
    return [r for r in read_recording(path) if isinstance(r, EstimateRecord)]


# The systemd unit's Nice=-10: on the vehicle the service runs above everything else on
# the board, and the FC it talks to has a processor of its own. Without the privilege to
# raise priority (not root) both processes simply run at the default.
SERVICE_NICE = -10


_PR_SET_PDEATHSIG = 1


def _child_setup() -> None:
    """In each child before it runs: the service's priority, and SIGTERM when the
    orchestrator dies however it dies (SIGKILL included), so no child outlives it."""
    try:
        os.nice(SERVICE_NICE)
    except OSError:
        pass
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the signal handlers below still stop the children
        pass


def log_tail(path: Path, lines: int = 5) -> str:
    """The last lines of a child's log, for a message (its own error is there)."""
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


class ChildFailed(RuntimeError):
    """A child process ended before it was ready; the message ends with its log's tail."""


def _wait_for(path: Path, deadline: float, proc: subprocess.Popen, log: Path | None = None) -> None:
    while not path.exists():
        if proc.poll() is not None:
            tail = log_tail(log) if log is not None else ""
            raise ChildFailed(f"process exited with {proc.returncode} before {path.name} appeared"
                              + (f"; its log ends:\n{tail}" if tail else ""))
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.05)


STOP_GRACE_S = 10.0  # for the vehicle and the service to stop on SIGINT before they are killed
VIRTUAL_FILE = "virtual.toml"


def load_virtual_config(extra: Path | None = None):
    """``[virtual]`` of ``config/virtual.toml`` merged with ``extra``'s, validated."""
    from sitl.virtual import VirtualVehicleConfig

    from .config import CONFIG_DIR, build, load_toml, merge

    table = load_toml(CONFIG_DIR / VIRTUAL_FILE).get("virtual", {})
    source = str(CONFIG_DIR / VIRTUAL_FILE)
    if extra is not None:
        table, source = merge(table, load_toml(extra).get("virtual", {})), str(extra)
    return build(VirtualVehicleConfig, table, source, "virtual")


def _sim_config(args):
    from .experiments import load_settings

    sim = load_settings(sim_overrides=list(args.noise) + [f"gnss.latency={args.delay}"]).sim
    return sim


def check_free(config) -> None:
    """Refuse a vehicle whose UDP ports or pty paths another process holds (a second
    ``sitl --vehicle-only``), naming the option that changes it; ValueError."""
    for name, link in (("companion", config.companion), ("gcs", config.gcs)):
        if link.local_port == 0:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((link.bind_host, link.local_port))
            except OSError as e:
                raise ValueError(f"UDP port {link.bind_host}:{link.local_port} is taken ({e.strerror}): another "
                                 f"vehicle running? choose another with --{name}-local-port") from None
    for name in ("gnss_pty", "mag_pty"):
        path = getattr(config, name)
        if path is not None and Path(path).is_symlink() and Path(path).exists():
            raise ValueError(f"{path} points to a live pty ({os.readlink(path)}): another vehicle running? "
                             f"remove it or choose another with --{name.replace('_', '-')}")


def run_vehicle_command(args) -> int:
    """``companion sitl --vehicle-only``: the virtual vehicle with the project's configuration."""
    from sitl.virtual import config_from_args, run_vehicle

    config = config_from_args(args, load_virtual_config(args.vehicle_config))
    check_free(config)
    summary = run_vehicle(_sim_config(args), config, duration_s=args.duration)
    pacing = summary["pacing"]
    print(f"stopped after {pacing['sim_s']:.1f} s: IMU lateness p99 {pacing['imu_lateness_p99_ms'] or 0:.2f} ms")
    return 0


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def write_toml(path: Path, tables: dict[str, dict]) -> None:
    """Flat ``[a.b]`` tables of scalars and arrays (what the overlays need)."""
    lines = []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    path.write_text("\n".join(lines))


class Loopback:
    """The two processes of one loopback flight in ``run.directory``: ``start_vehicle``,
    ``start_service`` (again after a kill, to test a restart), ``stop``, ``result``."""

    def __init__(self, trajectory_name: str, mode: int, run: LoopbackRun, *, seed: int = 0, delay: float = 0.0,
                 noise: list[str] = (), service_overrides: dict[str, dict] | None = None,
                 vehicle_faults: list[dict] = ()):
        from .experiments import load_settings, load_trajectory

        self.run, self.delay, self.noise = run, delay, list(noise)
        self.trajectory = load_trajectory(trajectory_name, mode)
        self.vehicle: subprocess.Popen | None = None
        self.service: subprocess.Popen | None = None
        self._logs: list = []
        self.wall0 = time.monotonic()
        start = self.trajectory.sample(0.0)
        sim_gnss = load_settings().sim.gnss
        virtual = load_virtual_config()
        companion_port = free_udp_port()
        # MAVLink 2 signing on the FC link, as a deployment should run it: a fresh key,
        # readable only by its owner, known to both ends.
        key = run.directory / "mavlink.key"
        fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32))
        vehicle_table = {
            "signing_key_file": str(key),
            "start_position": [float(start.p[0, 0]), float(start.p[0, 1]), 0.0],
            "start_yaw": float(start.yaw[0]),
            "gnss_pty": str(run.directory / "gnss"), "mag_pty": str(run.directory / "mag"),
            "truth_out": str(run.truth), "status_out": str(run.directory / "vehicle.json"), "seed": seed,
        }
        write_toml(run.vehicle_config, {
            "virtual": vehicle_table,
            "virtual.companion": {"local_port": free_udp_port(), "remote_port": companion_port},
            "virtual.gcs": {"local_port": free_udp_port(), "remote_port": free_udp_port()},
        })
        with run.vehicle_config.open("a") as f:
            for fault in vehicle_faults:
                f.write("[[virtual.faults]]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in fault.items()))
        service = {
            "service": {"vehicle_id": "sitl", "state_dir": str(run.directory)},
            "mission": {"trajectory": trajectory_name, "mode": mode, "start": "auto"},
            "links.fc": {"connection": f"udpin://127.0.0.1:{companion_port}", "signing_key_file": str(key)},
            "links.gnss.port": {"url": str(run.directory / "gnss")},
            "links.gnss.decoder": {"latency_s": delay, "origin_lat_deg": sim_gnss.origin_lat_deg,
                                   "origin_lon_deg": sim_gnss.origin_lon_deg, "origin_height_m": sim_gnss.origin_height},
            "links.mag.port": {"url": str(run.directory / "mag")},
            "links.mag.decoder": {"axes": list(virtual.mag_axes)},
            "telemetry": {"vehicle_id": "sitl"},
            "telemetry.session": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"], "multicast_scouting": False},
            "recording": {"path": str(run.directory)},
        }
        for name, table in (service_overrides or {}).items():
            service[name] = {**service.get(name, {}), **table}
        write_toml(run.service_config, service)

    def _spawn(self, args: list[str], log_name: str) -> subprocess.Popen:
        log = (self.run.directory / f"{log_name}.log").open("a")
        self._logs.append(log)
        return subprocess.Popen([sys.executable, "-m", "companion.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                                preexec_fn=_child_setup)

    def start_vehicle(self, timeout: float = 60.0) -> None:
        """The virtual vehicle; returns once its ports and ptys exist."""
        args = ["sitl", "--vehicle-only", "--vehicle-config", str(self.run.vehicle_config), "--delay", str(self.delay)]
        self.vehicle = self._spawn(args + [x for item in self.noise for x in ("--noise", item)], "vehicle")
        _wait_for(self.run.directory / "vehicle.json", time.monotonic() + timeout, self.vehicle,
                  self.run.directory / "vehicle.log")

    def start_service(self, recording: Path | None = None, summary: Path | None = None) -> subprocess.Popen:
        self.service = self._spawn(["run", "--config", str(self.run.service_config),
                                    "--record", str(recording or self.run.recording),
                                    "--summary", str(summary or self.run.summary)], "service")
        return self.service

    def wait_service(self, timeout: float) -> int | None:
        """The service's exit code, or None after stopping it at ``timeout``."""
        try:
            return self.service.wait(max(1.0, timeout))
        except subprocess.TimeoutExpired:
            stop_process(self.service, STOP_GRACE_S)
            return None

    def stop(self) -> None:
        for proc in (self.service, self.vehicle):
            if proc is not None:
                stop_process(proc, STOP_GRACE_S)
        for log in self._logs:
            log.close()
        self._logs = []

    def vehicle_summary(self) -> dict:
        """What the vehicle wrote at its stop: counters, pacing, events (``event`` key)."""
        return json.loads(self.run.truth.with_suffix(".json").read_text())

    def result(self) -> dict:
        """The scored flight (DESIGN.md keys, the service's latency, events and counters)."""
        run = self.run
        if not run.summary.exists():
            raise RuntimeError(f"the service left no summary; see {run.directory / 'service.log'}")
        status = json.loads(run.summary.read_text())
        estimates = load_estimates(run.recording) if run.recording.exists() else []
        result = score(self.trajectory, dict(np.load(run.truth)), status.get("trajectory_t0"), estimates)
        result.update({k: v for k, v in status.items() if k.startswith(("latency_ms", "mpc_solve_ms", "mpc_cpu"))})
        result.update({
            "phase": status["phase"], "failsafe_reason": status["failsafe_reason"],
            "crashed": any(e.get("event") == "crash" for e in self.vehicle_summary().get("events", [])),
            "controller_fallbacks": sum(v for k, v in status["pilot"].items() if k != "ticks"),
            "events": [e["kind"] for e in status["events"]], "wall_s": time.monotonic() - self.wall0,
            "run_directory": str(run.directory),
        })
        result["completed"] = result["completed"] and status["phase"] == "done"
        return result


def fly(loop: "Loopback", timeout: float | None = None) -> "Loopback":
    """Start ``loop``'s vehicle and service, wait for the service's flight (at most
    ``timeout``, default the trajectory + 120 s), stop both; the loop, for scoring."""
    limit = timeout if timeout is not None else loop.trajectory.duration + 120.0
    try:
        loop.start_vehicle()
        loop.start_service()
        loop.wait_service(limit - (time.monotonic() - loop.wall0))
    finally:
        loop.stop()
    return loop


def fly_loopback(trajectory_name: str, mode: int, run: LoopbackRun, *, timeout: float | None = None, **kwargs) -> dict:
    """Fly one loopback flight into ``run.directory`` (``Loopback`` options) and score it."""
    return fly(Loopback(trajectory_name, mode, run, **kwargs), timeout).result()


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the orchestrator (``signum``)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, frame) -> None:
    # Once: a second signal must not cut the children's stop short (it has its own timeouts).
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    raise Interrupted(signum)


# Beyond one IMU period of 2.5 ms a sample left the simulator late: it did not keep real time.
REAL_TIME_LATENESS_MS = 2.5


def _journal(result: dict, pacing: dict) -> list[str]:
    """What an operator must see beside the table: why it failed safe, whether the
    simulator kept real time."""
    lines = []
    if result.get("failsafe_reason"):
        lines.append(f"failsafe: {result['failsafe_reason']}")
    late = pacing.get("imu_lateness_max_ms")
    if late is not None and late > REAL_TIME_LATENESS_MS:
        lines.append(f"simulator missed real time: IMU samples up to {late:.1f} ms late "
                     f"(p99 {pacing.get('imu_lateness_p99_ms') or 0:.1f} ms; machine load?)")
    return lines


def run_sitl_command(args) -> int:
    """The loopback flight of ``companion sitl``. SIGINT/SIGTERM stop both children (they
    are waited for) and return 128 + the signal; the run's temporary folder is removed
    unless ``--keep``."""
    from .report import error_table, to_json

    if args.vehicle_only:
        return run_vehicle_command(args)
    _sim_config(args)  # a bad --noise is refused here, naming it, not in the vehicle's log
    directory = args.keep or Path(tempfile.mkdtemp(prefix="companion-sitl-"))
    directory.mkdir(parents=True, exist_ok=True)
    overrides, foxglove = None, None
    if args.foxglove is not None:
        # The ground bridge beside the loopback, on the service's telemetry endpoint.
        from .foxglove_bridge import FoxgloveConfig, parse_endpoint
        from .ground import GroundConfig, serve_foxglove
        from links.telemetry import SessionConfig

        host, port = parse_endpoint(args.foxglove)
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        overrides = {"telemetry.session": {"listen": [endpoint]}}
        foxglove = serve_foxglove(GroundConfig(session=SessionConfig(
            listen=(), connect=(endpoint,), multicast_scouting=False)), FoxgloveConfig(host=host, port=port))
        if foxglove is None:
            if args.keep is None:
                shutil.rmtree(directory, ignore_errors=True)
            return 1
    handlers = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = fly_loopback(args.trajectory, args.mode, LoopbackRun(directory), seed=args.seed or 0,
                              delay=args.delay, noise=args.noise, timeout=args.timeout, service_overrides=overrides)
        vehicle = LoopbackRun(directory).truth.with_suffix(".json")
        pacing = json.loads(vehicle.read_text()).get("pacing", {}) if vehicle.exists() else {}
    except Interrupted as e:
        print(f"companion sitl: {e}: vehicle and service stopped", file=sys.stderr)
        return 128 + e.signum
    except RuntimeError as e:  # a child failed; its log goes with the temporary folder
        tail = "" if isinstance(e, ChildFailed) else log_tail(directory / "service.log")
        print(f"companion sitl: {e}" + (f"; the service's log ends:\n{tail}" if tail else ""), file=sys.stderr)
        return 1
    finally:
        if foxglove is not None:
            foxglove.stop()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        if args.keep is None:
            shutil.rmtree(directory, ignore_errors=True)
    if args.json:
        print(to_json({**result, "vehicle_pacing": pacing}))
    else:
        title = f"loopback {args.trajectory} mode {args.mode}, delay {args.delay} s: {result['phase']}"
        print(title)
        for prefix in ("tracking", "estimation"):
            if f"{prefix}_position_rmse_m" in result:
                print(error_table(result, prefix, prefix))
        for k in ("latency_ms_median", "latency_ms_p99", "mpc_solve_ms_median", "mpc_solve_ms_p99"):
            if k in result:
                print(f"{k:24s}{result[k]:8.2f}")
        for line in _journal(result, pacing):
            print(line)
        print(f"files in {directory}" if args.keep else "files removed (--keep DIR keeps them)")
    return 0 if result["completed"] else 1
