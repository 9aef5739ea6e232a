"""A generic sensor CSV in: ``companion estimate --csv`` and ``companion calibrate-mag --csv``.

One header row, then one row per sample, comma-separated; an empty (or non-numeric) cell
means "no sample of that sensor in this row", so sensors at different rates share one file.
Columns (the project's frames and units):

=================================  =========================================================
``t``                              time of validity, s (any origin, increasing)
``gyro_x, gyro_y, gyro_z``         angular rate, rad/s, body FLU
``accel_x, accel_y, accel_z``      specific force, m/s², body FLU (+9.81 on z at rest, level)
``mag_x, mag_y, mag_z``            optional: magnetic field, body FLU, any unit
``lat, lon, alt``                  optional GNSS: degrees, degrees, m (one height datum)
``pos_e, pos_n, pos_u``            or GNSS in a local ENU frame, m (instead of lat/lon/alt)
``sigma_h, sigma_v``               optional: the fix's 1-σ, m (horizontal per axis, vertical)
``fix_quality``                    optional: NMEA GGA quality (default 1, single)
``vel_e, vel_n, vel_sigma``        optional: GNSS horizontal velocity and its 1-σ, m/s
=================================  =========================================================

Other files are read through a column mapping, ``NAME=HEADER[*SCALE]`` (comma-separated,
repeatable), e.g. ``t=SampleTimeFine*1e-6,gyro_x=Gyr_X*0.0174532925``; a negative scale
flips an axis (FRD → FLU: ``gyro_y=...*-1``). Unmapped names are looked up by their own
name. ``MAPPINGS`` holds named mappings for known exports (``xsens_dot``: the Xsens DOT raw
export, ``ansfl_imu``: the ANSFL dataset's IMU files).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from estimator import FixQuality, GnssFix

from .sensorlog import SensorLog, Stream, local_frame_and_fixes

NAMES = ("t", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z", "mag_x", "mag_y", "mag_z",
         "lat", "lon", "alt", "pos_e", "pos_n", "pos_u", "sigma_h", "sigma_v", "fix_quality",
         "vel_e", "vel_n", "vel_sigma")

_DEG = math.pi / 180.0
_XSENS_AXES = {f"accel_{a}": f"Acc_{a.upper()}" for a in "xyz"} | {
    f"gyro_{a}": f"Gyr_{a.upper()}*{_DEG!r}" for a in "xyz"}
MAPPINGS = {
    # Xsens DOT: sensor frame x forward, y left, z up (FLU), Acc m/s², Gyr deg/s, Mag
    # normalised to the field at calibration; SampleTimeFine in µs.
    "xsens_dot": {"t": "SampleTimeFine*1e-6", **_XSENS_AXES} | {f"mag_{a}": f"Mag_{a.upper()}" for a in "xyz"},
    "ansfl_imu": {"t": "time", **_XSENS_AXES},
}


def parse_columns(specs: list[str] | tuple[str, ...]) -> dict[str, tuple[str, float]]:
    """``--columns`` values → {name: (header, scale)}. Each spec is a named mapping or
    comma-separated ``NAME=HEADER[*SCALE]``; later ones override earlier ones."""
    out: dict[str, tuple[str, float]] = {}
    for spec in specs:
        items = MAPPINGS[spec].items() if spec in MAPPINGS else (_split(item) for item in spec.split(",") if item)
        for name, source in items:
            if name not in NAMES:
                raise ValueError(f"--columns: unknown column name {name!r} (known: {', '.join(NAMES)})")
            header, _, scale = source.partition("*")
            try:
                out[name] = (header.strip(), float(scale) if scale else 1.0)
            except ValueError:
                raise ValueError(f"--columns: {name}={source}: the scale after * is not a number") from None
    return out


def _split(item: str) -> tuple[str, str]:
    name, eq, source = item.partition("=")
    if not eq or not source:
        raise ValueError(f"--columns: {item!r} is not NAME=HEADER[*SCALE] or one of {', '.join(MAPPINGS)}")
    return name.strip(), source.strip()


def read_columns(path: str | Path, columns: dict[str, tuple[str, float]] | None = None) -> dict[str, np.ndarray]:
    """The mapped columns present in the file, as float arrays (NaN: empty cell)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no CSV file {path}")
    columns = columns or {}
    with path.open(newline="") as f:
        header = [h.strip() for h in next(csv.reader(f), [])]
    if not header:
        raise ValueError(f"{path}: empty file, expected a header row")
    where = {h: i for i, h in enumerate(header) if h}
    wanted = {name: columns.get(name, (name, 1.0)) for name in NAMES}
    missing = sorted(f"{n}={h}" for n, (h, _) in wanted.items() if n in columns and h not in where)
    if missing:
        raise ValueError(f"{path}: mapped columns not in the header: {', '.join(missing)}")
    present = {n: hs for n, hs in wanted.items() if hs[0] in where}
    if "t" not in present:
        raise ValueError(f"{path}: no time column (t, or map one: --columns t=HEADER[*SCALE])")
    idx = [where[h] for h, _ in present.values()]
    data = np.genfromtxt(path, delimiter=",", skip_header=1, usecols=idx, dtype=float, invalid_raise=False,
                         ndmin=2)
    out = {n: data[:, k] * scale for k, (n, (_, scale)) in enumerate(present.items())}
    t = out["t"]
    if not len(t) or not np.all(np.isfinite(t)):
        raise ValueError(f"{path}: the time column must have a number in every row")
    if np.any(np.diff(t) < 0.0):
        row = int(np.argmax(np.diff(t) < 0.0)) + 3  # file line: header, 1-based
        raise ValueError(f"{path}: time goes back at line {row}")
    return out


def _triple(cols: dict, prefix: str) -> np.ndarray | None:
    keys = [f"{prefix}_{a}" for a in "xyz"]
    if not any(k in cols for k in keys):
        return None
    if not all(k in cols for k in keys):
        raise ValueError(f"{prefix}: give all of {', '.join(keys)}")
    return np.column_stack([cols[k] for k in keys])


def mag_fields(path: str | Path, columns: dict[str, tuple[str, float]] | None = None) -> np.ndarray:
    """Every magnetometer sample (N, 3) of a CSV, for ``calibrate-mag``."""
    mag = _triple(read_columns(path, columns), "mag")
    if mag is None:
        raise ValueError(f"{path}: no mag_x/mag_y/mag_z columns (map them with --columns)")
    return mag[np.all(np.isfinite(mag), axis=1)]


def _gnss(cols: dict, t: np.ndarray):
    n = len(t)
    get = lambda k, default: cols.get(k, np.full(n, default))
    quality = get("fix_quality", float(FixQuality.SINGLE))
    sigma = np.column_stack([get("sigma_h", np.nan), get("sigma_h", np.nan), get("sigma_v", np.nan)])
    vel = np.column_stack([get("vel_e", np.nan), get("vel_n", np.nan)]) if "vel_e" in cols else None
    vsig = get("vel_sigma", np.nan)
    if all(k in cols for k in ("lat", "lon", "alt")):
        lla = np.column_stack([cols["lat"], cols["lon"], cols["alt"]])
        rows = np.all(np.isfinite(lla), axis=1)
        frame, fixes, _ = local_frame_and_fixes(t[rows], lla[rows], sigma[rows],
                                                np.nan_to_num(quality[rows]).astype(int),
                                                None if vel is None else vel[rows], vsig[rows])
        return frame, fixes
    if not all(f"pos_{a}" in cols for a in "enu"):
        return None, ()
    enu = np.column_stack([cols[f"pos_{a}"] for a in "enu"])
    fixes = tuple(
        GnssFix(t=float(t[i]), position=enu[i].copy(), sigma=sigma[i].copy(), fix_quality=FixQuality(int(quality[i])),
                velocity=None if vel is None or not np.all(np.isfinite(vel[i])) else vel[i].copy(),
                velocity_sigma=None if vel is None or not math.isfinite(vsig[i]) else float(vsig[i]))
        for i in np.flatnonzero(np.all(np.isfinite(enu), axis=1)))
    return None, fixes


def read_csv_log(path: str | Path, columns: dict[str, tuple[str, float]] | None = None) -> SensorLog:
    """A CSV (module docstring) as a :class:`~companion.sensorlog.SensorLog`; no reference."""
    cols = read_columns(path, columns)
    t = cols["t"]
    gyro, accel = _triple(cols, "gyro"), _triple(cols, "accel")
    if gyro is None or accel is None:
        raise ValueError(f"{path}: the estimator needs gyro_x/y/z and accel_x/y/z columns (map them with --columns)")
    imu = np.hstack([gyro, accel])
    rows = np.all(np.isfinite(imu), axis=1)
    mag = _triple(cols, "mag")
    mag_stream = None
    if mag is not None:
        m = np.all(np.isfinite(mag), axis=1)
        mag_stream = Stream(t[m], mag[m])
    frame, fixes = _gnss(cols, t)
    return SensorLog(source=str(path), imu=Stream(t[rows], imu[rows]), fixes=fixes,
                     fix_arrival=np.array([f.t for f in fixes]), mag=mag_stream, frame=frame,
                     info={"csv_columns": {n: f"{h}*{s:g}" for n, (h, s) in (columns or {}).items()}})
