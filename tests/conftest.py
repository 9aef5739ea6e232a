"""Shared test helpers (``from conftest import ...``: pytest puts ``tests/`` on the path) and
fixtures: the real PX4 SITL beside the project (``../shared/px4-sitl``)."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

PX4_DIR = Path(__file__).resolve().parents[2] / "shared" / "px4-sitl"
"""The real PX4 SITL + SIH build; tests that need it skip cleanly without it."""


@pytest.fixture
def px4(tmp_path):
    """A real PX4 SITL + SIH on a free instance (loopback); stopped (SIGINT, then SIGKILL)."""
    if not (PX4_DIR / "bin" / "px4").is_file():
        pytest.skip(f"no PX4 SITL in {PX4_DIR}")
    from sitl.px4_sitl import Px4Sitl

    sitl = Px4Sitl(PX4_DIR, tmp_path / "px4")
    sitl.start()
    try:
        yield sitl
    finally:
        sitl.stop()


def wait_for(cond, timeout_s: float = 5.0, step_s: float = 0.02) -> bool:
    """Poll ``cond`` until it holds or ``timeout_s`` passed; its last value."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(step_s)
    return cond()
