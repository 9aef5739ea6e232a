"""The virtual vehicle's configuration: its wires and the FC behaviour PX4 parameters would
set (``VirtualVehicleConfig``), scheduled device faults, and the command-line options that
override them."""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, replace

from links import MagDecoderConfig
from links.mag import AXES

from .virtual_mavlink import MavlinkPortConfig

DEVICES = ("gnss", "mag")


@dataclass(frozen=True)
class DeviceFault:
    """``device`` unplugged at ``at_s`` (simulated time since start, or since the first
    arming with ``after_arm``: mid-flight, whenever the flight starts) for ``duration_s``."""

    device: str = field(default="gnss", metadata={"choices": DEVICES})
    at_s: float = field(default=0.0, metadata={"range": (0.0, 1e6), "unit": "s"})
    duration_s: float = field(default=1.0, metadata={"range": (0.0, 1e6), "unit": "s"})
    after_arm: bool = False


@dataclass(frozen=True)
class VirtualVehicleConfig:
    """The virtual vehicle's wires and the FC behaviour PX4 parameters would set.

    ``gnss_pty`` / ``mag_pty``: symlink paths of the devices (None: in a fresh temporary
    directory, removed at stop). ``start_position`` ENU m, ``start_yaw`` ENU rad (on the
    ground for z = 0). ``utc_epoch_s``: UNIX UTC time of the simulation start, for the
    NMEA epochs and SYSTEM_TIME (fixed, so a seed replays the same sentences).
    ``mag_axes``: the magnetometer's mounting in ``MagDecoderConfig.axes`` terms (the sensor
    axis, with sign, along body forward, left, up); the default is a chip mounted FRD, so a
    companion must configure the same axes to read it.
    ``truth_out``: .npz written at stop (with a .json of counters and events beside it);
    ``status_out``: JSON with ports and pty paths written once the vehicle is up.
    ``signing_key_file``: enforce MAVLink 2 signing with this key (module docstring; the
    file as for ``links.FcLinkConfig.signing_key_file``: 32 raw bytes or 64 hex digits,
    readable by the owner only, else the vehicle refuses to start).
    """

    companion: MavlinkPortConfig = field(default_factory=MavlinkPortConfig)
    gcs: MavlinkPortConfig = field(
        default_factory=lambda: MavlinkPortConfig(local_port=18570, remote_port=14550, profile="normal")
    )
    system_id: int = field(default=1, metadata={"range": (1, 255)})
    component_id: int = field(default=1, metadata={"range": (1, 255)})
    gnss_pty: str | None = None
    mag_pty: str | None = None
    start_position: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0),
                                                       metadata={"range": (-1e5, 1e5), "unit": "m"})
    start_yaw: float = field(default=0.0, metadata={"range": (-math.pi, math.pi), "unit": "rad"})
    seed: int = field(default=0, metadata={"range": (0, 2**63 - 1)})
    utc_epoch_s: float = field(default=1717243200.0, metadata={"range": (0.0, 4e9), "unit": "s"})
    gnss_talker: str = field(default="GN", metadata={"choices": ("GN", "GP")})
    mag_axes: tuple[str, str, str] = field(default=("x", "-y", "-z"), metadata={"choices": AXES})
    # The FC's estimator needs this long after boot before preflight checks pass.
    arm_ready_s: float = field(default=2.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    arm_max_tilt: float = field(default=math.radians(20.0), metadata={"range": (0.0, math.pi), "unit": "rad"})
    # COM_DISARM_LAND / COM_DISARM_PRFLT; 0 disables.
    disarm_land_s: float = field(default=2.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    disarm_preflight_s: float = field(default=10.0, metadata={"range": (0.0, 600.0), "unit": "s"})
    # MIS_TAKEOFF_ALT / MPC_TKO_SPEED.
    takeoff_altitude: float = field(default=2.5, metadata={"range": (0.1, 100.0), "unit": "m"})
    takeoff_speed: float = field(default=1.0, metadata={"range": (0.1, 10.0), "unit": "m/s"})
    truth_out: str | None = None
    status_out: str | None = None
    truth_rate_hz: float = field(default=100.0, metadata={"range": (1.0, 1000.0), "unit": "Hz"})
    # Longest sleep between two advances. The loop also wakes at every IMU arrival and on
    # every datagram (a setpoint applies from the moment it is read), so one IMU period
    # loses nothing and costs half the CPU of 1 ms.
    step_s: float = field(default=0.0025, metadata={"range": (0.0002, 0.02), "unit": "s"})
    faults: tuple[DeviceFault, ...] = ()
    signing_key_file: str | None = None

    def __post_init__(self) -> None:
        MagDecoderConfig(axes=self.mag_axes)  # validates the axes



def add_vehicle_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options that override a ``VirtualVehicleConfig`` (see ``config_from_args``)."""
    parser.add_argument("--companion-port", type=int, default=None, help="UDP port the companion listens on (14540)")
    parser.add_argument("--companion-local-port", type=int, default=None,
                        help="vehicle's own port of that link (14580)")
    parser.add_argument("--gcs-port", type=int, default=None, help="UDP port a GCS listens on (14550)")
    parser.add_argument("--gcs-local-port", type=int, default=None, help="vehicle's own port of that link (18570)")
    parser.add_argument("--gnss-pty", default=None, metavar="PATH", help="symlink path of the GNSS pty")
    parser.add_argument("--mag-pty", default=None, metavar="PATH", help="symlink path of the magnetometer pty")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--truth-out", default=None, metavar="FILE.npz", help="truth log written at stop")
    parser.add_argument("--status-out", default=None, metavar="FILE.json", help="ports and ptys, written at start")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--signing-key-file", default=None, metavar="FILE",
                        help="enforce MAVLink 2 signing with this key (32 raw bytes or 64 hex digits, mode 600)")


def config_from_args(args: argparse.Namespace,
                     base: VirtualVehicleConfig = VirtualVehicleConfig()) -> VirtualVehicleConfig:
    """``base`` with the options of ``add_vehicle_arguments`` that were given."""
    def port(cfg: MavlinkPortConfig, remote, local) -> MavlinkPortConfig:
        changes = {k: v for k, v in (("remote_port", remote), ("local_port", local)) if v is not None}
        return replace(cfg, **changes)

    changes = {
        "companion": port(base.companion, args.companion_port, args.companion_local_port),
        "gcs": port(base.gcs, args.gcs_port, args.gcs_local_port),
    }
    for key in ("gnss_pty", "mag_pty", "seed", "truth_out", "status_out", "signing_key_file"):
        value = getattr(args, key)
        if value is not None:
            changes[key] = value
    return replace(base, **changes)
