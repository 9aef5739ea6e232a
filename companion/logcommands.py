"""The real-log command line: ``companion estimate --ulog|--csv`` and the magnetometer
inputs of ``companion calibrate-mag`` (``--recording``, ``--ulog``, ``--csv``); the
arguments are added by functions so that ``cli.py`` stays a list of parsers."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from . import cliargs as ca
from .sensorlog import SensorLog, estimate_log

def add_log_input_arguments(p):
    """``--ulog`` / ``--csv`` (+ ``--columns``, ``--mag-instance``): a real log as input;
    returns their argument group."""
    g = p.add_argument_group("real logs")
    g.add_argument("--ulog", type=ca.input_file, default=None, metavar="FLIGHT.ulg", help="a PX4 ULog")
    g.add_argument("--csv", type=ca.input_file, default=None, metavar="FILE.csv",
                   help="a sensor CSV (columns: README, companion/csvlog.py)")
    g.add_argument("--columns", action="append", default=[], metavar="NAME=HEADER[*SCALE],...",
                   help="CSV column mapping, or a named one: xsens_dot, ansfl_imu")
    g.add_argument("--mag-instance", type=ca.number(0, 15, kind=int), default=0, help="ULog magnetometer instance")
    return g


def add_log_estimate_arguments(p) -> None:
    """``companion estimate`` over a real log (its ``--delay``, ``--plot``, ``--json``,
    ``--config``, ``--preset`` apply too)."""
    g = add_log_input_arguments(p)
    g.add_argument("--nmea", type=ca.input_file, default=None, metavar="FILE",
                   help="with --ulog: GNSS from this NMEA capture instead of the log's (placed by UTC)")
    g.add_argument("--mag-declination", type=ca.number(-180.0, 180.0), default=None, metavar="DEG",
                   help="magnetic declination, east positive (default: the log's, else the config's)")


def load_log(args) -> SensorLog:
    if (args.ulog is None) == (args.csv is None):
        raise ValueError("give one of --ulog FILE or --csv FILE")
    if args.csv is not None:
        if getattr(args, "nmea", None) is not None:
            raise ValueError("--nmea goes with --ulog (a CSV carries its GNSS in columns)")
        from .csvlog import parse_columns, read_csv_log

        return read_csv_log(args.csv, parse_columns(args.columns))
    from .ulog import read_ulog, with_nmea

    log = read_ulog(args.ulog, args.mag_instance)
    return log if getattr(args, "nmea", None) is None else with_nmea(log, args.ulog, args.nmea)


def run_log_estimate(args) -> dict:
    """``companion estimate --ulog|--csv``: the configured estimator (``--config``,
    ``--preset``) over the log."""
    from .experiments import load_settings

    if args.fault or args.compare:
        raise ValueError("--fault and --compare are for the simulated flight, not a log")
    log = load_log(args)
    base = load_settings(args.config).estimator
    if args.preset:
        base = dataclasses.replace(base, preset=args.preset)
    declination = log.declination_rad
    if args.mag_declination is not None:
        declination = math.radians(args.mag_declination)
        log = dataclasses.replace(log, info={**log.info, "declination_source": "--mag-declination"})
    return estimate_log(log, base, args.delay, declination, args.plot)


def measured_mag_fields(args) -> tuple[Path, np.ndarray] | None:
    """The raw magnetometer samples ``calibrate-mag`` fits from ``--recording``, ``--ulog``
    or ``--csv`` (at most one), None for none of them."""
    given = [(name, path) for name in ("recording", "ulog", "csv") if (path := getattr(args, name, None)) is not None]
    if len(given) > 1:
        raise ValueError("calibrate-mag: give one of --recording, --ulog, --csv")
    if not given:
        return None
    name, path = given[0]
    if name == "recording":
        from .experiments import recorded_mag_fields

        return path, recorded_mag_fields(path)
    if name == "ulog":
        from .ulog import mag_fields

        return path, mag_fields(path, getattr(args, "mag_instance", 0))
    from .csvlog import mag_fields, parse_columns

    return path, mag_fields(path, parse_columns(getattr(args, "columns", [])))
