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

import dataclasses
import datetime as dt
import math
import random
import re
import sys
import tomllib
import typing
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_fuzz_nmea import fast

from companion.config import CONFIG_DIR, ConfigError, build, load_toml, parse_override
from companion.experiments import DEFAULT_FILES, ExperimentSettings, load_settings
from links.mag import MagDecoderConfig
from links.nmea import GnssDecoderConfig
from links.serial import SerialConfig

TARGETS = (ExperimentSettings, GnssDecoderConfig, MagDecoderConfig, SerialConfig)
"""The dataclasses built directly: the experiments' settings (every package's tables in
it) and the link configs the service loads."""


# --- generators: random.Random -> TOML text or tables -----------------------------------------

@dataclasses.dataclass(frozen=True)
class Key:
    """A leaf key of a settings dataclass: dotted path, type, field metadata, default."""

    path: tuple[str, ...]
    type: typing.Any
    metadata: typing.Mapping
    default: typing.Any


def leaf_keys(cls: type, prefix: tuple[str, ...] = ()) -> list[Key]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints[f.name]
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(tp):
            out += leaf_keys(tp, prefix + (f.name,))
        else:
            out.append(Key(prefix + (f.name,), tp, f.metadata, default))
    return out


KEYS = {cls: leaf_keys(cls) for cls in TARGETS}
TABLES = {cls: sorted({k.path[:i] for k in KEYS[cls] for i in range(1, len(k.path))}) for cls in TARGETS}

PATHS_AND_CODE = ("/etc/passwd", "file:///etc/shadow", "../../../../etc/hostname", "~/.ssh/id_rsa",
                  "$(touch /tmp/pwned)", "`id`", "__import__('os').system('id')", "{{7*7}}", "${HOME}",
                  "!!python/object/apply:os.system ['id']", "\\\\server\\share", "/dev/zero", "/proc/self/environ")
"""String values that look like paths, URLs, shell or template code: they stay strings."""
STRINGS = PATHS_AND_CODE + ("", "x", "ʇxǝʇ ⚠", "\x00", "a\nb", "1.0", "nan", "true", "x" * 100_000, "é" * 5000)
NUMBERS = (math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-320, 0.5, -1.0, 1e9,
           3.0, 0, 1, -1, 2**63 - 1, -(2**63), 2**64, 10**400, 7, 100)


def random_value(rng: random.Random, depth: int = 0):
    """A TOML value of a random type: numbers (NaN, inf, huge, tiny), booleans, strings
    (huge, control characters, path-like), dates, arrays (nested, mixed) and tables."""
    kind = rng.choice(("number", "number", "bool", "string", "date", "array", "table") if depth < 4 else
                      ("number", "bool", "string"))
    if kind == "number":
        return rng.choice(NUMBERS) if rng.random() < 0.7 else rng.uniform(-1e3, 1e3)
    if kind == "bool":
        return rng.random() < 0.5
    if kind == "string":
        return rng.choice(STRINGS)
    if kind == "date":
        return rng.choice((dt.date(1979, 5, 27), dt.datetime(1979, 5, 27, 7, 32, tzinfo=dt.timezone.utc),
                           dt.time(7, 32), dt.datetime(9999, 12, 31, 23, 59, 59)))
    if kind == "array":
        return [random_value(rng, depth + 1) for _ in range(rng.choice((0, 1, 2, 3, 3, 9)))]
    return {rng.choice(("a", "mass", "rate_hz", "x y", "ü", "")): random_value(rng, depth + 1)
            for _ in range(rng.randint(0, 3))}


def good_value(rng: random.Random, key: Key):
    """A value of the key's type, inside its range, one of its choices (or its default)."""
    tp, meta = key.type, key.metadata
    if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType")):
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        elems = [args[0]] * rng.randint(0, 4) if len(args) == 2 and args[1] is Ellipsis else list(args)
        return [good_value(rng, Key(key.path, e, meta, None)) for e in elems]
    lo, hi = meta.get("range", (-1e6, 1e6))
    if tp is float:
        return rng.choice((lo, hi, rng.uniform(lo, hi)))
    if tp is int:
        return rng.choice((int(lo), int(hi), rng.randint(int(lo), int(hi))))
    if tp is bool:
        return rng.random() < 0.5
    if tp is str:
        return rng.choice(meta["choices"]) if "choices" in meta else rng.choice(STRINGS)
    if tp is np.ndarray:
        return np.asarray(key.default).tolist()
    assert dataclasses.is_dataclass(tp), key  # (NoiseParams | None): a table of defaults
    return {}


def random_table(rng: random.Random, cls: type = ExperimentSettings) -> dict:
    """A table for ``cls``: known keys with good values, values of any type, values just
    out of range, unknown keys, deeply nested tables and arrays."""
    table: dict = {}
    for _ in range(rng.randint(0, 8)):
        r = rng.random()
        if r < 0.45:
            key = rng.choice(KEYS[cls])
            path, value = key.path, good_value(rng, key)
        elif r < 0.7:
            path, value = rng.choice(KEYS[cls]).path, random_value(rng)
        elif r < 0.8:
            key = rng.choice(KEYS[cls])
            lo, hi = key.metadata.get("range", (0, 1))
            path, value = key.path, rng.choice((lo - abs(lo) * 1e-9 - 1e-300, hi + abs(hi) * 1e-9 + 1e-300))
        elif r < 0.9:
            base = rng.choice(TABLES[cls] + [()])
            path, value = base + (rng.choice(("massive", "include", "__class__", "__init__", "eval", "x")),), 1
        else:
            depth = rng.choice((10, 100, 400, 3000))
            base = rng.choice(KEYS[cls]).path if rng.random() < 0.5 else rng.choice(TABLES[cls] + [()])
            if rng.random() < 0.5:
                path, value = base + ("deep",) * min(depth, 400), 1
            else:
                path, value = base or ("deep",), Raw("[" * depth + "1.0" + "]" * depth)
        node = table
        for k in path[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                break
        else:
            node[path[-1]] = value
    return table


@dataclasses.dataclass(frozen=True)
class Raw:
    """A TOML value written as is (arrays nested deeper than a recursive writer goes)."""

    text: str


def toml_text(table: dict) -> str:
    """TOML for a table: every leaf as a dotted key at the top (so nothing is defined twice),
    a table inside an array as an inline table."""
    lines = []

    def leaves(node: dict, prefix: tuple[str, ...]):
        for k, v in node.items():
            if isinstance(v, dict) and v:
                yield from leaves(v, prefix + (k,))
            else:
                yield prefix + (k,), v

    for path, value in leaves(table, ()):
        lines.append(f"{'.'.join(_toml_key(k) for k in path)} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_key(k: str) -> str:
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else _toml_string(k)


def _toml_string(s: str) -> str:
    out = []
    for c in s:
        if c in "\\\"":
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04X}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _toml_value(v) -> str:
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


def mutated_default_file(rng: random.Random) -> bytes:
    """One of the shipped config files with a few random edits: characters replaced,
    deleted or inserted, lines duplicated or dropped."""
    data = bytearray((CONFIG_DIR / rng.choice(DEFAULT_FILES)).read_bytes())
    for _ in range(rng.randint(1, 6)):
        i = rng.randrange(len(data))
        op = rng.randrange(5)
        if op == 0:
            data[i] = rng.randrange(256)
        elif op == 1:
            del data[i]
        elif op == 2:
            data.insert(i, rng.choice(b"=[]{}\"'#.,\n0123456789e-+ abcnaif"))
        else:
            start = data.rfind(b"\n", 0, i) + 1
            end = data.find(b"\n", i) + 1 or len(data)
            if op == 3:
                data[start:start] = data[start:end]
            else:
                del data[start:end]
    return bytes(data)


def random_document(rng: random.Random) -> bytes:
    """A configuration file: a generated table as TOML (mostly), a mutated shipped file,
    random text or random bytes."""
    r = rng.random()
    if r < 0.6:
        return toml_text(random_table(rng)).encode("utf-8", "surrogatepass")
    if r < 0.85:
        return mutated_default_file(rng)
    if r < 0.95:
        return "".join(rng.choices("[]{}=\"'#.,\n\t 0123456789abcdefinsemaltrue_-:", k=rng.randint(0, 300))).encode()
    return rng.randbytes(rng.randint(0, 300))


PYTHON_ONLY = (None, b"bytes", {1, 2}, 1j, object(), np.float64("nan"), np.int64(3), np.array([1.0, 2.0]), (1.0, 2.0),
               range(3), type("F", (float,), {})(2.0), type("S", (str,), {})("x"))
"""Values a table built in Python may hold that TOML cannot."""


def python_table(rng: random.Random, cls: type) -> dict:
    """A ``random_table`` for ``cls`` with some values swapped for Python-only ones."""
    table = random_table(rng, cls)
    stack = [table]
    while stack:
        node = stack.pop()
        for k, v in node.items():
            if isinstance(v, dict):
                stack.append(v)
            elif rng.random() < 0.3:
                node[k] = rng.choice(PYTHON_ONLY)
    return table


# --- what a loaded settings object must be ----------------------------------------------------

def check_valid(obj) -> None:
    """Every field of a loaded dataclass has its declared type, lies in its range and
    choices; arrays are finite and have their default's shape."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        _check_value(getattr(obj, f.name), hints[f.name], f.metadata, default, f.name)


def _check_value(v, tp, meta, default, name: str) -> None:
    if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType")):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        assert v is not None or len(args) < len(typing.get_args(tp)), name
        if v is not None:
            _check_value(v, args[0], meta, default, name)
        return
    if dataclasses.is_dataclass(tp):
        assert isinstance(v, tp), name
        check_valid(v)
    elif typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        elems = [args[0]] * len(v) if len(args) == 2 and args[1] is Ellipsis else list(args)
        assert isinstance(v, tuple) and len(v) == len(elems), name
        for x, e in zip(v, elems):
            _check_value(x, e, meta, None, name)
    elif tp is np.ndarray:
        assert v.shape == np.shape(default) and np.all(np.isfinite(v)), name
    else:
        assert isinstance(v, tp) and (tp is bool or not isinstance(v, bool)), (name, v)  # a default may be np.float64
        if "range" in meta:
            lo, hi = meta["range"]
            assert lo <= v <= hi and math.isfinite(v), (name, v)
        if "choices" in meta:
            assert v in meta["choices"], (name, v)


def load_outcome(path: Path, full: bool = True) -> str:
    """How ``load_settings`` took the extra file at ``path`` (``full``; else only its own
    step of it, ``build`` on the file's table, 20 times faster): ``ok`` (a valid settings
    object), ``error`` (a ConfigError naming the file and the key or table) or
    ``not_toml`` (a ConfigError naming the file); anything else fails."""
    try:
        settings = load_settings([path]) if full else build(ExperimentSettings, load_toml(path), str(path))
    except ConfigError as e:
        msg = str(e)
        assert msg.startswith(f"{path}: "), msg
        try:
            tomllib.loads(path.read_bytes().decode("utf-8"))
        except (ValueError, RecursionError):
            return "not_toml"
        assert re.match(rf"{re.escape(str(path))}: (key|table) '[^']*'", msg), msg
        return "error"
    check_valid(settings)
    return "ok"


def build_outcome(cls: type, table: dict) -> str:
    """``ok`` or ``error`` for ``build`` on a table; anything but a valid instance or a
    ConfigError naming the source fails."""
    try:
        obj = build(cls, table, "src")
    except ConfigError as e:
        assert str(e).startswith("src: "), str(e)
        return "error"
    assert isinstance(obj, cls)
    check_valid(obj)
    return "ok"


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



# --- properties over generated files and tables ---------------------------------------------

@fast(150)
@given(seed=st.integers(0, 2**32 - 1))
def test_any_file_gives_valid_settings_or_an_error_naming_file_and_key(tmp_path_factory, seed):
    path = tmp_path_factory.mktemp("cfg") / "extra.toml"
    path.write_bytes(random_document(random.Random(seed)))
    load_outcome(path)


@fast(200)
@given(seed=st.integers(0, 2**32 - 1), cls=st.sampled_from(TARGETS))
def test_any_table_builds_a_valid_dataclass_or_an_error_naming_the_source(seed, cls):
    build_outcome(cls, python_table(random.Random(seed), cls))


def override_outcome(text: str) -> str:
    """``parse_override`` of any text: a non-empty key path, or a ConfigError."""
    try:
        path, _ = parse_override(text)
    except ConfigError:
        return "error"
    assert path and all(isinstance(k, str) and k for k in path)
    return "ok"


@fast(100)
@given(text=st.text(max_size=200))
def test_any_override_parses_or_is_a_config_error(text):
    override_outcome(text)



# --- a config file cannot run code or read other files --------------------------------------

_AUDITED = ("open", "exec", "compile", "subprocess.Popen", "os.system", "os.exec", "os.posix_spawn", "os.spawn",
            "socket.connect", "import", "pickle.find_class", "ctypes.dlopen")
_events: list[tuple[str, tuple]] | None = None
_ANNOTATION = re.compile(rb"[\w.\[\], |]+")


def _audit(event: str, args: tuple) -> None:
    if _events is not None and event.startswith(_AUDITED):
        _events.append((event, args))


sys.addaudithook(_audit)  # process-wide and permanent: it records only inside watched()


def watched(fn, *args):
    """``fn(*args)`` and the audited events it caused."""
    global _events
    _events = []
    try:
        result = fn(*args)
    finally:
        events, _events = _events, None
    return result, events


def test_path_like_and_code_like_values_stay_strings_and_nothing_else_is_opened(tmp_path):
    # Every free string key of the settings, set to each path- or code-looking value.
    keys = [k for cls in TARGETS for k in KEYS[cls] if k.type is str and "choices" not in k.metadata]
    assert keys
    for value in PATHS_AND_CODE:
        for cls in TARGETS:
            for key in (k for k in KEYS[cls] if k in keys):
                table: dict = {}
                node = table
                for part in key.path[:-1]:
                    node = node.setdefault(part, {})
                node[key.path[-1]] = value
                path = tmp_path / "extra.toml"
                path.write_text(toml_text(table))
                if cls is ExperimentSettings:  # it reads the shipped files too
                    obj, events = watched(load_settings, [path])
                else:
                    obj, events = watched(lambda p: build(cls, load_toml(p), str(p)), path)
                for part in key.path:
                    obj = getattr(obj, part)
                assert obj == value
                opened = {Path(a[0]) for e, a in events if e == "open"}
                assert all(p == path or (p.parent == CONFIG_DIR and p.suffix == ".toml") for p in opened), opened
                # typing.get_type_hints compiles and evaluates the dataclasses' own
                # annotations (strings under `from __future__ import annotations`): only those.
                compiled = [a[0] for e, a in events if e == "compile"]
                assert all(isinstance(src, bytes) and _ANNOTATION.fullmatch(src) for src in compiled), compiled
                assert {e for e, _ in events} <= {"open", "compile", "exec"}


def test_there_is_no_include():
    for text in ('include = "/etc/passwd"', '[include]\npath = "/etc/passwd"', '__include__ = "x.toml"',
                 'vehicle = {__class__ = 1}', '"__init__" = 1', 'mpc.__dict__ = {}'):
        with pytest.raises(ConfigError, match="unknown key"):
            build(ExperimentSettings, tomllib.loads(text), "src")
