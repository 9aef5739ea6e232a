"""Argument types and ranges of the ``companion`` command line, in one place.

Every option is checked once, when it is parsed, with the range the configuration gives
the same quantity (a GNSS latency is [0, 2] s on every command because
``EstimatorConfig.gnss_latency_s`` says so), and a refusal names the option. File
arguments are checked for what the command will do with them: an input must be a readable
file, an output must not be a directory and its folder must exist, a recording must not
overwrite another.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from pathlib import Path
from typing import Callable, NoReturn

from estimator import EstimatorConfig

# UDP/TCP ports a user may name (0 would mean "any", which the other end cannot find).
PORT_RANGE = (1, 65535)
# The trajectory CSV sample period: below 1 ms the export of a 20 s race is 20 000+ rows
# per millisecond and soon hangs; above 1 s it no longer samples a flight.
CSV_DT_RANGE = (0.001, 1.0)
# Durations and limits in seconds: more than a day is a typing error.
SECONDS_MAX = 86400.0


def config_range(cls: type, name: str) -> tuple[float, float]:
    """The ``range`` metadata of a configuration dataclass field (the one source of a range)."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return field.metadata["range"]


# GNSS latency of the experiments and the loopback (simulated and configured alike).
LATENCY_RANGE = config_range(EstimatorConfig, "gnss_latency_s")


def _number(text: str, kind: type) -> float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def number(lo: float, hi: float, kind: type = float, *, lo_open: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    def parse(text: str) -> float:
        value = _number(text, kind)
        if value < lo or value > hi or (lo_open and value == lo):
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(f"{text} is out of range, accepted {left}{lo:g}, {hi:g}]")
        return value
    parse.__name__ = "integer" if kind is int else "number"  # argparse names the type in its messages
    return parse


latency = number(*LATENCY_RANGE)
positive_seconds = number(0.0, SECONDS_MAX, lo_open=True)
port = number(*PORT_RANGE, kind=int)
csv_dt = number(*CSV_DT_RANGE)
count = number(1, 10**6, kind=int)
seed = number(0, 2**32 - 1, kind=int)
mode = number(1, 3, kind=int)  # the most modes a library trajectory has (race); each checks its own


def input_file(text: str) -> Path:
    """argparse type: an existing, readable regular file."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a directory, expected a file")
    if not path.is_file():  # a FIFO or a device would block the read below, or never end
        raise argparse.ArgumentTypeError(f"{text}: not a regular file")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"{text}: cannot be read (permission denied)")
    try:  # root passes os.access for any mode; the open is what counts
        with path.open("rb") as f:
            f.read(1)
    except OSError as e:
        raise argparse.ArgumentTypeError(f"{text}: cannot be read: {e.strerror or e}") from None
    return path


def input_name(text: str) -> str:
    """argparse type: :func:`input_file`, kept as the text (for options read as strings)."""
    input_file(text)
    return text


def output_file(text: str) -> Path:
    """argparse type: a file the command may write: not a directory, in a folder that exists."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a directory, expected a file name")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: folder {path.parent} does not exist")
    return path


def new_file(text: str) -> Path:
    """argparse type: an output that must not replace an existing file (a recording)."""
    path = output_file(text)
    if path.exists():
        raise argparse.ArgumentTypeError(f"{text}: exists; a recording is never overwritten, choose another name")
    return path


def output_dir(text: str) -> Path:
    """argparse type: a folder to write into (created if missing), not a file."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a file, expected a folder")
    return path


def trajectory(text: str) -> str:
    """argparse type: a library name, or a CSV file that exists (its content is checked
    when loaded, see ``companion.trajectories.check_csv``)."""
    if text.endswith(".csv"):
        input_file(text)
    return text


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``companion fly: argument --delay: ...``) and exit 2."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def retype(parser: argparse.ArgumentParser, types: dict[str, Callable[[str], object]]) -> None:
    """Give options another package added (``sitl.virtual.add_vehicle_arguments``) the
    checked types of this module, by destination name."""
    for action in parser._actions:
        if action.dest in types:
            action.type = types[action.dest]
