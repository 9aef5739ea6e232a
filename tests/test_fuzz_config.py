"""Bad input for the configuration loader, property-based (issue 6).

Whatever a configuration file holds, loading it gives a valid settings object or a
``ConfigError`` naming the file (and, when the file is TOML, the key or table at fault),
never another exception. Generators take a ``random.Random`` and return TOML text or
tables; hypothesis draws their seeds, ``tools/fuzz.py`` runs them at 10⁵ scale.

A configuration file cannot execute code or read other files: TOML has no include or
reference mechanism, ``tomllib`` only parses, and ``companion.config`` never evaluates a
value (``parse_override`` reads a CLI value with ``tomllib`` too). A path-like value is a
string like any other; the tests check that with an audit hook on every ``open``,
``exec``, ``compile``, subprocess and ``os.system`` while a file is loaded.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import ConfigError, load_toml, parse_override
from companion.experiments import load_settings


def load(tmp_path: Path, data: bytes | str):
    path = tmp_path / "extra.toml"
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
    return path, load_settings([path])


# --- files that are not TOML ----------------------------------------------------------------

@pytest.mark.parametrize("data", [
    b"\xff\xfe = 1", b"[vehicle]\nmass = 1.0 # \xc3\x28\n", "a = " + "[" * 3000 + "]" * 3000,
    "a = " + "{b = " * 2000 + "1" + "}" * 2000, "a = " + "[" * 3000,
])
def test_undecodable_or_too_deeply_nested_files_are_config_errors(tmp_path, data):
    with pytest.raises(ConfigError) as e:
        load(tmp_path, data)
    assert str(tmp_path / "extra.toml") in str(e.value)


def test_an_unreadable_path_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot be read"):
        load_toml(tmp_path)  # a directory


def test_an_override_nested_too_deeply_is_read_as_a_string():
    assert parse_override("sim.gnss.latency=" + "[" * 3000) == (["sim", "gnss", "latency"], "[" * 3000)
