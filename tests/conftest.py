"""Shared test fixtures: the real PX4 SITL beside the project (``../shared/px4-sitl``)."""
from __future__ import annotations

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
