"""Trajectories by name or CSV file, from the configured library (``config/trajectories.toml``).

Kept apart from ``experiments`` so the vehicle's commands (``run``, ``trajectory``) load a
trajectory without importing the simulator.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from estimator import quaternion as quat
from offboard import LibraryConfig, Trajectory, export_csv, library, load_csv
from offboard.csvtraj import read_columns

from .config import CONFIG_DIR, build, load_toml


@functools.lru_cache(maxsize=1)
def library_config() -> LibraryConfig:
    """The trajectory library (track waypoints, mode limits) from ``config/trajectories.toml``."""
    path = CONFIG_DIR / "trajectories.toml"
    return build(LibraryConfig, load_toml(path), str(path))


log = logging.getLogger("companion.trajectories")

# Trajectories whose planning costs seconds to minutes (the race: time allocation and
# corridor rounds of min-snap solves): planned once, kept on disk as rpg CSV; the planning
# is announced on stderr (stdout stays the command's result, e.g. JSON).
PLANNED_ONCE = ("race",)
# A plan is kept only if its CSV reads back this close to it (else it is planned every time).
_CACHE_POSITION_TOL_M = 1e-3
_CACHE_ATTITUDE_TOL_DEG = 0.1
_CACHE_DT_S = 0.01  # the longest sample period of the cached CSV


def trajectory_cache_dir() -> Path:
    """``$AGILE_COMPANION_CACHE/trajectories``, default ``~/.cache/agile-companion/trajectories``."""
    root = os.environ.get("AGILE_COMPANION_CACHE") or Path.home() / ".cache" / "agile-companion"
    return Path(root) / "trajectories"


def _definition_key(name: str, mode: int, overrides: dict) -> str:
    """Hash of everything a plan depends on: name, mode, overrides, the library table and
    the planner's source (a changed planner plans again)."""
    sources = b"".join((Path(library.__file__).parent / f).read_bytes()
                       for f in ("polynomial.py", "library.py", "csvtraj.py", "flatness.py"))
    text = repr((name, mode, sorted(overrides.items()), library_config())).encode()
    return hashlib.sha256(text + sources).hexdigest()[:16]


def _reads_back(planned: Trajectory, loaded: Trajectory) -> bool:
    t = np.linspace(0.0, min(planned.duration, loaded.duration), 20001)
    a, b = planned.sample(t), loaded.sample(t)
    return (float(np.max(np.abs(a.p - b.p))) <= _CACHE_POSITION_TOL_M
            and float(np.degrees(np.max(quat.angle_between(a.q, b.q)))) <= _CACHE_ATTITUDE_TOL_DEG)


def _plan(name: str, mode: int, overrides: dict) -> Trajectory:
    print(f"planning the {name} trajectory (mode {mode}) ...", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    traj = library.make_trajectory(name, mode, library_config(), **overrides)
    print(f"planned the {name} trajectory in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    return traj


def make_trajectory(name: str, mode: int = 1, **overrides) -> Trajectory:
    """A named trajectory of the configured library (see ``offboard.library.make_trajectory``).

    ``PLANNED_ONCE`` trajectories come from the on-disk cache (``trajectory_cache_dir``,
    keyed by ``_definition_key``) when planned before: always the CSV's reading, also right
    after planning, so a run flies the same reference whether or not it planned."""
    if name not in PLANNED_ONCE:
        return library.make_trajectory(name, mode, library_config(), **overrides)
    path = trajectory_cache_dir() / f"{name}-{mode}-{_definition_key(name, mode, overrides)}.csv"
    if not path.is_file():
        planned = _plan(name, mode, overrides)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            # A grid that ends on the trajectory's end, so the CSV's lap ends at rest too.
            export_csv(planned, tmp, dt=planned.duration / math.ceil(planned.duration / _CACHE_DT_S))
        except OSError as e:  # a read-only home: plan every time, fly all the same
            log.warning("%s mode %d: cannot cache the plan in %s (%s)", name, mode, path.parent, e)
            return planned
        if not _reads_back(planned, load_csv(tmp)):
            tmp.unlink()
            log.warning("%s mode %d: the plan does not survive its CSV; not cached", name, mode)
            return planned
        os.replace(tmp, path)  # atomic: parallel planners (sweep workers) may race here
    traj = load_csv(path)
    traj.name = name
    return traj


def check_csv(path: str | Path) -> None:
    """Refuse a trajectory file a flight must not start from, with a message naming it: not
    there or unreadable, not numbers, fewer than two samples (a header alone), a value that
    is not finite (a NaN row arms and takes off, then fails safe)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on an empty file; the length check says it
            cols = read_columns(path)
    except IndexError:  # no data rows: numpy reads them as a single empty column
        cols = {}
    except OSError as e:
        raise ValueError(f"{path}: cannot be read: {e.strerror or e}") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not an rpg-format CSV of numbers: {e}") from None
    n = min((len(c) for c in cols.values()), default=0)
    if n < 2:
        raise ValueError(f"{path}: {n} sample(s); a trajectory needs at least two")
    for name, col in cols.items():
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            # Row numbers as a text editor shows them (the header is line 1).
            raise ValueError(f"{path}: column {name} is not finite on line {bad[0] + 2} ({bad.size} value(s))")


def load_trajectory(name: str, mode: int = 1) -> Trajectory:
    """A named trajectory of the library or an rpg-format CSV file (checked by :func:`check_csv`)."""
    if name.endswith(".csv"):
        check_csv(name)
    try:
        return make_trajectory(name, mode)
    except TypeError as e:  # an override the trajectory does not take
        raise ValueError(str(e)) from None
