"""Trajectories by name or CSV file, from the configured library (``config/trajectories.toml``).

Kept apart from ``experiments`` so the vehicle's commands (``run``, ``trajectory``) load a
trajectory without importing the simulator.
"""
from __future__ import annotations

import functools
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from offboard import LibraryConfig, Trajectory, library
from offboard.csvtraj import read_columns

from .config import CONFIG_DIR, build, load_toml


@functools.lru_cache(maxsize=1)
def library_config() -> LibraryConfig:
    """The trajectory library (track waypoints, mode limits) from ``config/trajectories.toml``."""
    path = CONFIG_DIR / "trajectories.toml"
    return build(LibraryConfig, load_toml(path), str(path))


# The race's time-optimal plan takes 10-45 s on a loaded two-core machine: say so, on
# stderr (stdout stays the command's result, e.g. JSON).
SLOW_TRAJECTORIES = ("race",)


def make_trajectory(name: str, mode: int = 1, **overrides) -> Trajectory:
    """A named trajectory of the configured library (see ``offboard.library.make_trajectory``)."""
    if name not in SLOW_TRAJECTORIES:
        return library.make_trajectory(name, mode, library_config(), **overrides)
    print(f"planning the {name} trajectory (mode {mode}) ...", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    traj = library.make_trajectory(name, mode, library_config(), **overrides)
    print(f"planned the {name} trajectory in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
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
