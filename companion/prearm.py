"""Pre-arm checks, as PX4's commander runs them before it lets a vehicle arm: each a pure
function of the configuration (and the files and devices it names) returning ``Check``s.

Two kinds:

- **Start-up checks** (``service_checks``): what ``companion run --check-config`` prints and
  ``companion run`` refuses to start on: the mission's trajectory (known, mode valid,
  finite, within the configured vehicle's thrust; body rates beyond the vehicle's limits
  are a warning: the controller clips a short spike, as the race's Split-S has), the MAVLink
  signing key and the telemetry's TLS/credential files (present, regular, private: mode
  0600, key length), the state and recording folders (writable), the devices (present;
  not blocking ``run``, which waits for a device that is not plugged in yet).
- **Runtime checks**, for the flight state machine to call on its live data while it
  waits on the ground (they need measurements, not files): the magnetometer's heading
  against the FC's own attitude (``check_heading_vs_fc``), the field's dip sign against the
  hemisphere (``check_mag_dip``: wrong magnetometer axes flip it), the GNSS position
  against the FC's GLOBAL_POSITION_INT (``check_gnss_vs_fc``), stream rates
  (``check_stream_rates``).

A ``Check`` is ``ok`` or not, and of a ``kind``: a failed ``error`` refuses the flight
(``run`` exits, the state machine must not arm); a failed ``device`` fails
``--check-config`` (on the vehicle the devices must be there) while ``run`` starts and
waits for it; a ``warning`` is reported only.
"""
from __future__ import annotations

import math
import os
import stat
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from estimator import LocalFrame
from offboard import Trajectory, VehicleParams

# Trajectory sampling for the feasibility check: fine enough to see the race's sharpest
# corner (tens of ms), ~10k samples for a 25 s race.
SAMPLE_DT_S = 0.0025
# A signing key is 32 bytes (MAVLink 2); links.load_signing_key reads it.
PRIVATE_MODE_MASK = 0o077


@dataclass(frozen=True)
class Check:
    """One check's verdict: ``name`` (dotted, e.g. ``trajectory.thrust``), ``ok``, a short
    ``detail`` an operator can act on, ``kind`` (module docstring)."""

    name: str
    ok: bool
    detail: str
    kind: str = "error"

    def as_dict(self) -> dict:
        return asdict(self)


KINDS = ("error", "device", "warning")


def failures(checks: Iterable[Check], at_start: bool = True) -> list[Check]:
    """The failed checks that refuse: at start-up (``run``) the errors, else (``--check-config``)
    the devices too."""
    refusing = ("error",) if at_start else ("error", "device")
    return [c for c in checks if not c.ok and c.kind in refusing]


# --- the trajectory ---------------------------------------------------------------------------

def check_trajectory(traj: Trajectory, vehicle: VehicleParams, dt: float = SAMPLE_DT_S) -> list[Check]:
    """Finite everywhere, positive duration, collective thrust within the vehicle's
    (blocking), body rates within ``vehicle.body_rate_max`` (a warning, with how long and
    how far beyond)."""
    if not (math.isfinite(traj.duration) and traj.duration > 0.0):
        return [Check("trajectory.finite", False, f"duration {traj.duration} s")]
    ref = traj.sample(np.append(np.arange(0.0, traj.duration, dt), traj.duration))
    fields = {name: getattr(ref, name) for name in ("p", "v", "a", "q", "omega", "thrust")}
    bad = [name for name, x in fields.items() if not np.all(np.isfinite(x))]
    if bad:
        first = min(int(np.flatnonzero(~np.all(np.isfinite(fields[n].reshape(len(ref.t), -1)), axis=1))[0])
                    for n in bad)
        return [Check("trajectory.finite", False, f"{', '.join(bad)} not finite from t = {ref.t[first]:.2f} s")]
    out = [Check("trajectory.finite", True, f"{traj.duration:.1f} s, all samples finite")]
    thrust = ref.thrust * vehicle.mass  # mass-normalised collective (m/s²) -> N
    peak = float(thrust.max())
    out.append(Check("trajectory.thrust", peak <= vehicle.thrust_max,
                     f"peak collective thrust {peak:.1f} N of the vehicle's {vehicle.thrust_max:.1f} N"
                     + ("" if peak <= vehicle.thrust_max else f" at t = {ref.t[int(thrust.argmax())]:.2f} s")))
    limit = np.asarray(vehicle.body_rate_max)
    over = np.abs(ref.omega) > limit
    if over.any():
        axis = int(np.argmax((np.abs(ref.omega) / limit).max(axis=0)))
        peak_rate = float(np.degrees(np.abs(ref.omega[:, axis]).max()))
        detail = (f"body rate beyond the vehicle's limit for {over.any(axis=1).sum() * dt:.2f} s, peak "
                  f"{peak_rate:.0f} deg/s about {'xyz'[axis]} (limit {np.degrees(limit[axis]):.0f})")
    else:
        detail = f"peak body rate {np.degrees(np.abs(ref.omega).max()):.0f} deg/s, within the limits"
    out.append(Check("trajectory.rates", not over.any(), detail, "warning"))
    return out


def check_mission(name: str, mode: int, load: Callable[[str, int], Trajectory],
                  vehicle: VehicleParams) -> list[Check]:
    """``mission.trajectory`` / ``mission.mode`` loadable (a known name, a mode it has, a CSV
    that is there and finite: ``load`` refuses the rest with ValueError/OSError) and feasible."""
    try:
        traj = load(name, mode)
    except (OSError, ValueError, TypeError) as e:
        return [Check("mission.trajectory", False, f"{name!r} mode {mode}: {e}")]
    return [Check("mission.trajectory", True, f"{name!r} mode {mode}")] + check_trajectory(traj, vehicle)


# --- secrets ----------------------------------------------------------------------------------

def _private_file(name: str, path: str | Path) -> tuple[Check | None, os.stat_result | None]:
    """A failed check if ``path`` is missing, not a regular file or readable by others."""
    try:
        st = os.stat(path)
    except OSError as e:
        return Check(name, False, f"{path}: {e.strerror}"), None
    if not stat.S_ISREG(st.st_mode):
        return Check(name, False, f"{path}: not a regular file"), None
    if st.st_mode & PRIVATE_MODE_MASK:
        return Check(name, False, f"{path}: mode {stat.S_IMODE(st.st_mode):04o}, group or others may read it "
                                  f"(chmod 600)"), None
    return None, st


def check_signing_key(path: str | None) -> list[Check]:
    """The MAVLink 2 signing key (``links.fc.signing_key_file``), if configured: present,
    private, 32 raw bytes or 64 hex digits (the loader's own rule)."""
    if not path:
        return [Check("links.fc.signing_key_file", True, "not configured (FC link unsigned)", "warning")]
    from links import SigningKeyError, load_signing_key

    try:
        load_signing_key(path)
    except SigningKeyError as e:
        return [Check("links.fc.signing_key_file", False, str(e))]
    return [Check("links.fc.signing_key_file", True, f"{path}: 32-byte key, mode 0600")]


# Which telemetry session files hold secrets (private), which are public (certificates).
_SECRET_FILES = ("tls_private_key", "auth_password_file", "auth_dictionary_file")
_PUBLIC_FILES = ("tls_root_ca", "tls_certificate")


def check_session_files(session: Any) -> list[Check]:
    """The telemetry session's files (``links.telemetry.SessionConfig``), each that is set:
    certificates present and readable; the private key and credential files also private.
    Telemetry whose files are missing opens no session: the vehicle flies, but silently."""
    out = []
    for name in _PUBLIC_FILES + _SECRET_FILES:
        path = getattr(session, name)
        if not path:
            continue
        key = f"telemetry.session.{name}"
        if name in _SECRET_FILES:
            failed, _ = _private_file(key, path)
            out.append(failed or Check(key, True, f"{path}: mode 0600"))
        elif not Path(path).is_file() or not os.access(path, os.R_OK):
            out.append(Check(key, False, f"{path}: missing or unreadable"))
        else:
            out.append(Check(key, True, str(path)))
    return out


# --- the vehicle's filesystem and devices -------------------------------------------------------

def check_writable_dir(name: str, path: str | Path) -> Check:
    """A folder the service writes (``service.state_dir``, ``recording.path``): there or
    creatable, and writable by this user."""
    path = Path(path)
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent  # the service creates what is missing below it
    if not probe.is_dir():
        return Check(name, False, f"{path}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        return Check(name, False, f"{path}: {probe} is not writable by uid {os.getuid()}")
    return Check(name, True, str(path) + ("" if probe == path else f" (created under {probe})"))


def device_path(url: str) -> str | None:
    """The local device a serial URL or MAVLink connection names, None for a network or
    virtual one (``socket://``, ``udpin://``, ``loop://``)."""
    text = url.strip()
    if text.startswith("serial://"):
        text = text[len("serial://"):]
    elif text.startswith("serial:"):
        text = text[len("serial:"):]
    if not text.startswith("/"):
        return None
    device, sep, baud = text.rpartition(":")
    return device if sep and baud.isdigit() else text


def check_device(name: str, url: str, enabled: bool = True) -> Check:
    """A device is present and ours to open (kind ``device``: the service waits for one
    that is plugged later)."""
    if not enabled:
        return Check(name, True, "disabled", "device")
    path = device_path(url)
    if path is None:
        return Check(name, True, f"{url} (not a local device)", "device")
    if not os.path.exists(path):
        return Check(name, False, f"{path} not present (cable? udev rule config/udev?)", "device")
    if not os.access(path, os.R_OK | os.W_OK):
        return Check(name, False, f"{path}: no read/write permission for uid {os.getuid()} (group dialout?)",
                     "device")
    return Check(name, True, path, "device")


def service_checks(settings: Any, load: Callable[[str, int], Trajectory]) -> list[Check]:
    """Every start-up check of ``companion run`` over its settings (``ServiceSettings``)."""
    links = settings.links
    out = check_mission(settings.mission.trajectory, settings.mission.mode, load, settings.vehicle)
    out += check_signing_key(links.fc.signing_key_file)
    out += check_session_files(settings.telemetry.session)
    out.append(check_writable_dir("service.state_dir", settings.service.state_dir))
    if settings.recording.enabled:
        out.append(check_writable_dir("recording.path", settings.recording.path))
    out.append(check_device("links.fc.connection", links.fc.connection))
    out.append(check_device("links.gnss.port.url", links.gnss.port.url, links.gnss.enabled))
    out.append(check_device("links.mag.port.url", links.mag.port.url, links.mag.enabled))
    return out


def verdict(checks: list[Check], at_start: bool = False) -> str:
    """The short human verdict: one line per check in order, the failures marked, then the
    outcome (see :func:`failures`)."""
    failed = failures(checks, at_start)
    warned = [c for c in checks if not c.ok and c not in failed]
    lines = [f"{'FAIL' if c in failed else 'warn' if not c.ok else 'ok':>4s}  {c.name:32s} {c.detail}"
             for c in checks]
    lines.append(f"{'NOT READY' if failed else 'ready'}: {len(failed)} failed, {len(warned)} warning(s), "
                 f"{len(checks)} checks")
    return "\n".join(lines)


# --- runtime checks (for the flight state machine) ------------------------------------------------

def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def check_heading_vs_fc(mag_heading_rad: float, fc_yaw_rad: float, tolerance_deg: float = 15.0) -> Check:
    """The estimator's magnetometer heading against the FC's own yaw (its EKF2 with its own
    compass), both ENU yaw: a wrong axis mapping or a bad calibration disagrees by tens of
    degrees while the estimator's own σ looks fine."""
    diff = math.degrees(abs(_wrap(mag_heading_rad - fc_yaw_rad)))
    if not math.isfinite(diff):
        return Check("runtime.heading_vs_fc", False, "heading or FC yaw not finite")
    return Check("runtime.heading_vs_fc", diff <= tolerance_deg,
                 f"magnetometer heading {diff:.1f} deg from the FC's yaw (tolerance {tolerance_deg:g})")


def check_mag_dip(field_body: np.ndarray, accel_body: np.ndarray, latitude_deg: float,
                  min_latitude_deg: float = 15.0) -> Check:
    """At rest, the field's dip against gravity: the Earth's field points down in the
    northern hemisphere and up in the southern (beyond ~15° from the equator), so a
    magnetometer whose axes are mapped wrongly (z flipped) shows the wrong sign.
    ``accel_body`` is the specific force (+g up at rest, FLU); latitude from the GNSS."""
    m, f = np.asarray(field_body, float), np.asarray(accel_body, float)
    nm, nf = np.linalg.norm(m), np.linalg.norm(f)
    if not (np.isfinite(nm) and np.isfinite(nf)) or nm == 0.0 or nf == 0.0:
        return Check("runtime.mag_dip", False, "field or acceleration missing")
    dip = math.degrees(math.asin(float(np.clip(-(m @ f) / (nm * nf), -1.0, 1.0))))  # + = pointing down
    if abs(latitude_deg) < min_latitude_deg:
        return Check("runtime.mag_dip", True, f"dip {dip:.0f} deg (near the equator: sign not checked)", "warning")
    want = 1.0 if latitude_deg > 0 else -1.0
    ok = dip * want > 0
    return Check("runtime.mag_dip", ok, f"dip {dip:+.0f} deg at latitude {latitude_deg:+.1f}"
                 + ("" if ok else ": the wrong sign for this hemisphere (magnetometer axes?)"))


def check_gnss_vs_fc(gnss_lla: tuple[float, float, float], fc_lla: tuple[float, float, float],
                     tolerance_m: float = 10.0) -> Check:
    """The RTK receiver's position against the FC's GLOBAL_POSITION_INT (its own GPS), each
    (latitude °, longitude °, height m): both must place the vehicle in the same spot within
    the FC GPS's own error (metres)."""
    values = (*gnss_lla, *fc_lla)
    if not all(math.isfinite(v) for v in values):
        return Check("runtime.gnss_vs_fc", False, "a position is not finite")
    fc = np.array([math.radians(fc_lla[0]), math.radians(fc_lla[1]), fc_lla[2]])
    enu = LocalFrame.from_degrees(*gnss_lla).to_enu(fc)
    horizontal = float(np.hypot(enu[0], enu[1]))
    return Check("runtime.gnss_vs_fc", horizontal <= tolerance_m,
                 f"FC position {horizontal:.1f} m from the RTK fix horizontally, {enu[2]:+.1f} m vertically "
                 f"(tolerance {tolerance_m:g} m)")


def check_stream_rates(measured_hz: dict[str, float], expected_hz: dict[str, float],
                       tolerance: float = 0.5) -> list[Check]:
    """Each expected stream arrives at no less than ``(1 - tolerance)`` of its rate."""
    out = []
    for name, want in expected_hz.items():
        got = measured_hz.get(name, 0.0)
        out.append(Check(f"runtime.rate.{name}", got >= (1.0 - tolerance) * want,
                         f"{got:.1f} Hz of {want:g} Hz"))
    return out
