"""``companion sitl --autopilot px4``: the loopback flight against the real PX4 SITL + SIH.

The same flight as the virtual loopback (``companion.loopback``), with the vehicle replaced:
PX4 SITL with its SIH quadrotor (``sitl.px4_sitl``) runs in a fresh working directory on a
free instance, ``sitl.px4_bridge`` makes the RTK NMEA and magnetometer lines from SIH's truth
(the ``[sim.gnss]`` / ``[sim.mag]`` models, ``--delay``, ``--noise``) and logs that truth, and
the service flies with ``config/px4_sih.toml`` (the SIH airframe) over its real links.
Scoring, the JSON keys and the summary are the virtual loopback's (``Loopback.result``).

PX4 spawns at its SIH_LOC_* point facing north; the bridge puts the service's ENU origin
where that point is under the trajectory's start, so the flight takes off where it stands.
The trajectory is flown as given, or with ``TRAJECTORY_OVERRIDES`` (``make_trajectory``
overrides, e.g. a lower ``v_max`` for what the SIH airframe can fly), written to the run
directory as a CSV for the service.
"""
from __future__ import annotations

import math
import os
import secrets
import tempfile
import time
from pathlib import Path

from offboard import export_csv
from sitl import DeviceFault, Px4Bridge, Px4BridgeConfig, Px4NotFound, Px4Sitl, px4_files
from sitl.process import stop_process

from .config import CONFIG_DIR
from .loopback import STOP_GRACE_S, Loopback, LoopbackRun, fly, free_tcp_port, write_toml

PX4_DIR = Path(__file__).resolve().parents[2] / "shared" / "px4-sitl"
"""``../shared/px4-sitl`` beside the project."""

SIH_CONFIG = CONFIG_DIR / "px4_sih.toml"

PX4_READY_TIMEOUT_S = 60.0

TRAJECTORY_OVERRIDES: dict[tuple[str, int], dict] = {
    # SIH spawns facing north (ENU yaw +90°); the library's hover and line face east.
    ("hover", 1): {"yaw": math.pi / 2},
    ("line", 1): {"yaw": math.pi / 2},
    # What the SIH airframe can fly: 20 N on 1 kg (planned to 87.5 % of it, as the library
    # plans the default airframe) leaves ~10 m/s² horizontally; 72 s for the full track.
    ("race", 1): {"v_max": 5.0, "a_max": 4.0, "thrust_max": 17.5},
}
"""Per (trajectory, mode): what ``--autopilot px4`` changes by default."""


class Px4Loopback(Loopback):
    """One flight of the service against PX4 SITL + SIH in ``run.directory``:
    ``start_vehicle`` (PX4 and the bridge), ``start_service``, ``stop``, ``result``.

    ``overrides``: ``make_trajectory`` overrides (default ``TRAJECTORY_OVERRIDES``);
    ``faults``: device faults of the bridge; ``px4_params``: PX4 parameters set before
    the flight (default: PX4's own defaults); ``signing``: the service signs what it sends
    with a fresh key (this PX4 build verifies nothing and signs nothing: see README)."""

    def __init__(self, trajectory_name: str, mode: int, run: LoopbackRun, *, px4_dir: Path = PX4_DIR,
                 seed: int = 0, delay: float = 0.0, noise: list[str] = (), overrides: dict | None = None,
                 service_overrides: dict[str, dict] | None = None, faults: list[DeviceFault] = (),
                 signing: bool = False, px4_params: dict[str, float] | None = None):
        from .experiments import load_settings, make_trajectory
        from .loopback import load_virtual_config

        px4_files(px4_dir)  # missing files stop here, named
        self.run, self.delay, self.noise = run, delay, list(noise)
        if overrides is None:
            overrides = TRAJECTORY_OVERRIDES.get((trajectory_name, mode), {})
        self.trajectory = make_trajectory(trajectory_name, mode, **overrides)
        self.vehicle = self.service = None
        self._logs: list = []
        self.wall0 = time.monotonic()
        self.px4 = Px4Sitl(px4_dir, run.directory / "px4", params=px4_params)
        sim = load_settings(sim_overrides=list(noise) + [f"gnss.latency={delay}"]).sim
        start = self.trajectory.sample(0.0)
        self.bridge_config = Px4BridgeConfig(
            gnss_pty=str(run.directory / "gnss"), mag_pty=str(run.directory / "mag"),
            display_port=self.px4.ports.display_remote, px4_port=self.px4.ports.display_local,
            spawn_xy=(float(start.p[0, 0]), float(start.p[0, 1])), mag_axes=tuple(load_virtual_config().mag_axes),
            seed=seed, faults=tuple(faults), truth_out=str(run.truth))
        self._sim = sim
        self.bridge: Px4Bridge | None = None
        self._trajectory_file = run.directory / "trajectory.csv"
        self._signing = signing
        self._service_overrides = service_overrides or {}

    def start_vehicle(self, timeout: float = PX4_READY_TIMEOUT_S) -> None:
        """PX4 (until it is ready for take-off) and the bridge (until the frame is fixed),
        then the service's configuration, which needs the frame's origin."""
        self.bridge = Px4Bridge(self._sim.gnss, self._sim.mag, self.bridge_config)
        self.bridge.start()
        self.px4.start(timeout)
        self.px4.wait_ready(timeout)
        lat, lon, h = self.bridge.wait_origin(timeout)
        export_csv(self.trajectory, self._trajectory_file)
        links_fc = {"connection": f"udpin://127.0.0.1:{self.px4.ports.offboard_remote}"}
        if self._signing:
            key = self.run.directory / "mavlink.key"
            fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32))
            links_fc["signing_key_file"] = str(key)
        service = {
            "service": {"vehicle_id": "px4-sitl", "state_dir": str(self.run.directory)},
            "mission": {"trajectory": str(self._trajectory_file), "mode": 1, "start": "auto"},
            "links.fc": links_fc,
            "links.gnss.port": {"url": self.bridge_config.gnss_pty},
            "links.gnss.decoder": {"latency_s": self.delay, "origin_lat_deg": lat, "origin_lon_deg": lon,
                                   "origin_height_m": h},
            "links.mag.port": {"url": self.bridge_config.mag_pty},
            "links.mag.decoder": {"axes": list(self.bridge_config.mag_axes)},
            "telemetry": {"vehicle_id": "px4-sitl"},
            "telemetry.session": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"], "multicast_scouting": False},
            "recording": {"path": str(self.run.directory)},
        }
        for name, table in self._service_overrides.items():
            service[name] = {**service.get(name, {}), **table}
        write_toml(self.run.service_config, service)

    def start_service(self, recording: Path | None = None, summary: Path | None = None):
        self.service = self._spawn(["run", "--config", str(SIH_CONFIG), "--config", str(self.run.service_config),
                                    "--record", str(recording or self.run.recording),
                                    "--summary", str(summary or self.run.summary)], "service")
        return self.service

    def stop(self) -> None:
        if self.service is not None:
            stop_process(self.service, STOP_GRACE_S)
        self.px4.stop()
        if self.bridge is not None:
            self.bridge.stop()
        for log in self._logs:
            log.close()
        self._logs = []

    def px4_modes(self) -> list[tuple[float, str, str]]:
        """PX4's mode changes as its HEARTBEAT reported them: (t, main, sub)."""
        return [(e["t"], e["main"], e["sub"]) for e in self.vehicle_summary()["events"] if e["event"] == "mode"]


def fly_px4_loopback(trajectory_name: str, mode: int, run: LoopbackRun, *, timeout: float | None = None,
                     **kwargs) -> dict:
    """Fly one flight against PX4 SITL into ``run.directory`` and score it; the result adds
    ``px4_modes`` (PX4's mode sequence) and ``px4_final_mode``."""
    loop = fly(Px4Loopback(trajectory_name, mode, run, **kwargs), timeout)
    result = loop.result()
    modes = loop.px4_modes()
    result["px4_modes"] = [f"{main}.{sub}" if sub else main for _, main, sub in modes]
    result["px4_final_mode"] = result["px4_modes"][-1] if modes else None
    return result


def run_px4_command(args) -> int:
    """``companion sitl --autopilot px4``: exit 0 completed without a crash, 1 not, 2 PX4
    files missing (or ``--vehicle-only``, which is the virtual vehicle's)."""
    import sys

    from .report import error_table, to_json

    if args.vehicle_only:
        print("companion sitl: --vehicle-only runs the virtual vehicle; PX4 SITL runs by itself "
              f"(see {PX4_DIR / 'README.md'})", file=sys.stderr)
        return 2
    px4_dir = args.px4 or PX4_DIR
    try:
        px4_files(px4_dir)
    except Px4NotFound as e:
        print(f"companion sitl: {e}", file=sys.stderr)
        return 2
    directory = args.keep or Path(tempfile.mkdtemp(prefix="companion-px4-"))
    directory.mkdir(parents=True, exist_ok=True)
    result = fly_px4_loopback(args.trajectory, args.mode, LoopbackRun(directory), px4_dir=px4_dir,
                              seed=args.seed or 0, delay=args.delay, noise=args.noise, timeout=args.timeout)
    if args.json:
        print(to_json(result))
    else:
        print(f"PX4 SITL {args.trajectory} mode {args.mode}, delay {args.delay} s: {result['phase']}"
              f" (PX4 modes {' -> '.join(result['px4_modes'])})")
        for prefix in ("tracking", "estimation"):
            if f"{prefix}_position_rmse_m" in result:
                print(error_table(result, prefix, prefix))
        for k in ("latency_ms_median", "latency_ms_p99", "mpc_solve_ms_median", "mpc_solve_ms_p99"):
            if k in result:
                print(f"{k:24s}{result[k]:8.2f}")
        print(f"files in {directory}")
    # A flight the service ran to its end while the vehicle lay on the ground is no success.
    return 0 if result["completed"] and not result["crashed"] else 1
