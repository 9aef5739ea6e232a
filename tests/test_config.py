"""The config loader refuses what it cannot accept, naming file, key and accepted range."""
from dataclasses import dataclass, field

import pytest

from companion.config import ConfigError, apply_overrides, build, load_toml
from offboard import VehicleParams


@dataclass(frozen=True)
class Inner:
    rate_hz: float = field(default=5.0, metadata={"range": (0.1, 100.0)})
    name: str = field(default="a", metadata={"choices": ("a", "b")})


@dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    gains: tuple[float, float, float] = field(default=(1.0, 2.0, 3.0), metadata={"range": (0.0, 10.0)})
    count: int = 3
    enabled: bool = True


def test_builds_nested_tables_and_keeps_defaults():
    cfg = build(Outer, {"inner": {"rate_hz": 10}, "gains": [0, 1, 2]}, "x.toml")
    assert cfg.inner.rate_hz == 10.0 and cfg.inner.name == "a"
    assert cfg.gains == (0.0, 1.0, 2.0) and cfg.count == 3


@pytest.mark.parametrize(
    "table, needle",
    [
        ({"inner": {"rate": 1}}, "inner.rate': unknown key"),
        ({"inner": {"rate_hz": 1000}}, "accepted [0.1, 100.0]"),
        ({"inner": {"rate_hz": "fast"}}, "expected a number"),
        ({"inner": {"name": "c"}}, "not one of a, b"),
        ({"gains": [1, 2]}, "expected 3 values"),
        ({"gains": [1, 2, 30]}, "gains[2]"),
        ({"count": 2.5}, "expected an integer"),
        ({"enabled": 1}, "expected true or false"),
        ({"inner": 3}, "expected a table"),
    ],
)
def test_rejects_bad_values_with_a_clear_message(table, needle):
    with pytest.raises(ConfigError) as e:
        build(Outer, table, "vehicle.toml")
    assert "vehicle.toml" in str(e.value) and needle in str(e.value)


def test_overrides_parse_toml_values():
    t = apply_overrides({"inner": {"rate_hz": 5}}, ["inner.rate_hz=20", "gains=[1,1,1]", "inner.name=b"])
    cfg = build(Outer, t)
    assert cfg.inner.rate_hz == 20.0 and cfg.gains == (1.0, 1.0, 1.0) and cfg.inner.name == "b"


def test_vehicle_params_validate(tmp_path):
    p = tmp_path / "v.toml"
    p.write_text("mass = 1.2\ninertia = [0.002, 0.002, 0.003]\n")
    v = build(VehicleParams, load_toml(p), str(p))
    assert v.mass == 1.2 and v.inertia == (0.002, 0.002, 0.003)
    p.write_text("mass = -1\n")
    with pytest.raises(ConfigError, match="mass"):
        build(VehicleParams, load_toml(p), str(p))
    p.write_text("mass = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(p)


def test_vehicle_commands_never_import_the_simulator(tmp_path):
    """``run`` (its checks) and ``trajectory`` work on the vehicle's install, which has no
    numba and no matplotlib: they must not import ``sitl`` (which needs numba)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = ("import sys; from companion.cli import main; "
            "main(['run', '--set', 'mission.trajectory=hover', '--check-config']); main(['trajectory', 'line']); "
            "print(sorted(m for m in ('sitl', 'numba', 'matplotlib', 'mavsdk') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                            env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stderr


def test_defaults_come_from_the_checkout_or_the_environment(tmp_path, monkeypatch):
    from companion import config

    assert config.defaults_dir() == config.CONFIG_DIR and (config.CONFIG_DIR / "companion.toml").is_file()
    monkeypatch.setenv(config.ENV_CONFIG_DIR, str(tmp_path))
    assert config.defaults_dir() == tmp_path
