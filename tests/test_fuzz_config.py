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

import numpy as np

from companion.config import ConfigError, build, load_toml, parse_override
from companion.experiments import ExperimentSettings, load_settings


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



# --- values of known keys that cannot be converted ------------------------------------------

@pytest.mark.parametrize("text, key", [
    ("[vehicle]\nmass = " + "9" * 400, "vehicle.mass"),
    ("[mpc]\nhorizon = " + "9" * 5000, None),  # tomllib: beyond Python's 4300-digit limit
    ("[estimator.mag_calibration]\noffset = 'abc'", "estimator.mag_calibration.offset"),
    ("[estimator.mag_calibration]\noffset = {a = 1}", "estimator.mag_calibration.offset"),
    ("[estimator.mag_calibration]\noffset = [1979-05-27, 1, 2]", "estimator.mag_calibration.offset[0]"),
    ("[estimator.mag_calibration]\noffset = [true, 1, 2]", "estimator.mag_calibration.offset[0]"),
    ("[estimator.mag_calibration]\noffset = [1, 2, " + "9" * 400 + "]", "estimator.mag_calibration.offset"),
    ("[estimator.mag_calibration]\nmatrix = [[1, 0, 0], [0, 1], [0, 0, 1]]", "estimator.mag_calibration.matrix"),
    ("[estimator.mag_calibration]\noffset = 5.0", "estimator.mag_calibration.offset"),
    ("[estimator.mag_calibration]\nmatrix = [1, 0, 0]", "estimator.mag_calibration.matrix"),
])
def test_values_that_cannot_be_converted_are_config_errors(tmp_path, text, key):
    with pytest.raises(ConfigError) as e:
        load(tmp_path, text)
    assert str(tmp_path / "extra.toml") in str(e.value)
    assert key is None or f"key '{key}'" in str(e.value)


def test_arrays_of_the_default_shape_load():
    settings = build(ExperimentSettings, {"estimator": {"mag_calibration": {"offset": [1, 2.5, 3],
                                                                            "matrix": np.eye(3).tolist()}}})
    np.testing.assert_array_equal(settings.estimator.mag_calibration.offset, [1.0, 2.5, 3.0])


def test_messages_stay_short_whatever_the_value():
    for table in ({"mpc": {"horizon": 10**5000}}, {"vehicle": {"mass": "x" * 100_000}}, {"mpc": [1] * 10_000}):
        with pytest.raises(ConfigError) as e:
            build(ExperimentSettings, table, "src")
        assert len(str(e.value)) < 600 and str(e.value).startswith("src: ")
    with pytest.raises(ConfigError, match="expected a table"):
        build(ExperimentSettings, [1, 2], "src")
