"""The README's deployment steps on a fresh venv (issue 13): ``python -m venv``, ``pip install
.`` of a copy of the repository, the operator's site file in an ``/etc``-like folder,
``companion run --config ... --check-config`` and ``companion trajectory line``.

Needs the package registry (pip's wheel cache makes it ~20-40 s; the first run downloads
numpy, casadi, ...). Marked ``deploy``: part of ``make test``; ``pytest -m deploy`` runs it
alone, ``pytest -m "not deploy"`` leaves it out (offline).

What differs from the README, and why: the copy is installed as the current user, not with
sudo into /opt; the site file points the devices at pseudo-terminals and the folders into
the test's directory ("sudoedit ..." in the README), and flies ``hover`` so the check does
not spend tens of seconds planning the race.
"""
from __future__ import annotations

import os
import pty
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Not copied: build products, the developer's venv, caches.
IGNORE = shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__", ".pytest_cache",
                                ".hypothesis", "out", "*.mcap")
PIP_TIMEOUT_S = 600.0

pytestmark = pytest.mark.deploy


def sh(*args, cwd: Path, timeout: float = 120.0, env: dict | None = None) -> subprocess.CompletedProcess:
    # The installed command is tested, not this checkout: no PYTHONPATH.
    env = {k: v for k, v in (env or os.environ).items() if k != "PYTHONPATH"}
    return subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """``python3 -m venv .venv && .venv/bin/pip install .`` in a copy of the repository."""
    base = tmp_path_factory.mktemp("deploy")
    repo = base / "agile-companion"
    shutil.copytree(ROOT, repo, ignore=IGNORE)
    result = sh(sys.executable, "-m", "venv", ".venv", cwd=repo)
    assert result.returncode == 0, result.stderr
    result = sh(repo / ".venv/bin/pip", "install", "-q", ".", cwd=repo, timeout=PIP_TIMEOUT_S)
    assert result.returncode == 0, result.stderr[-3000:]
    return repo


def test_vehicle_install_has_the_defaults_and_none_of_the_extras(installed):
    python = installed / ".venv/bin/python"
    probe = ("import importlib.util as u, companion.config as c; "
             "print(c.CONFIG_DIR); print(*(u.find_spec(m) is not None for m in ('numba', 'matplotlib', 'mavsdk')))")
    result = sh(python, "-c", probe, cwd=installed.parent)  # not from the copy: the installed package
    assert result.returncode == 0, result.stderr
    config_dir, extras = result.stdout.strip().splitlines()
    assert "site-packages" in config_dir and (Path(config_dir) / "companion.toml").is_file()
    assert extras == "False False False"
    # Every package of the checkout is in the wheel (pyproject lists them by hand).
    site = Path(config_dir).parents[1]
    packages = {str(p.parent.relative_to(ROOT)) for p in ROOT.glob("*/**/__init__.py")
                if p.relative_to(ROOT).parts[0] not in ("tests", "tools", ".venv", "build")}
    assert packages and all((site / p / "__init__.py").is_file() for p in packages), packages


def test_readme_deployment_steps(installed, tmp_path):
    companion = installed / ".venv/bin/companion"
    etc = tmp_path / "etc" / "agile-companion"
    etc.mkdir(parents=True)
    shutil.copy(installed / "config" / "companion.toml", etc)  # sudo install -m 644 config/companion.toml ...
    fds = [pty.openpty() for _ in range(3)]
    try:
        fc, gnss, mag = (os.ttyname(s) for _, s in fds)
        site = etc / "companion.toml"
        text = site.read_text()
        for old, new in [("/dev/fc", fc), ('"/dev/gnss"', f'"{gnss}"'), ('"/dev/mag"', f'"{mag}"'),
                         ('trajectory = "race"', 'trajectory = "hover"'),
                         ("/var/lib/agile-companion", str(tmp_path / "var"))]:
            assert old in text
            text = text.replace(old, new)
        site.write_text(text)  # sudoedit /etc/agile-companion/companion.toml
        result = sh(companion, "run", "--config", site, "--check-config", cwd=tmp_path)
        assert result.returncode == 0, result.stdout + result.stderr
        assert result.stdout.strip().splitlines()[-1].startswith("ready: 0 failed")
        assert "Traceback" not in result.stderr
    finally:
        for m, s in fds:
            os.close(m)
            os.close(s)
    result = sh(companion, "trajectory", "line", cwd=tmp_path)
    assert result.returncode == 0 and "Duration (s)" in result.stdout, result.stderr
    # The simulator is an extra: its commands say what to install instead of a traceback.
    for argv in (["fly", "--trajectory", "hover"], ["sitl", "--vehicle-only"]):
        result = sh(companion, *argv, cwd=tmp_path)
        assert result.returncode == 2 and "[sim]" in result.stderr and "Traceback" not in result.stderr, argv
    result = sh(companion, "--help", cwd=tmp_path)
    assert result.returncode == 0 and "inspect" in result.stdout
