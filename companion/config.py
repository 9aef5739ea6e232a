"""TOML configuration into the packages' typed dataclasses, validated.

Each package defines frozen dataclasses for its own settings; a field's ``metadata`` may
carry ``range=(lo, hi)`` (inclusive, applied to every element of a tuple) and ``choices``.
This module turns TOML tables into those dataclasses and refuses, with a message naming
the file, the dotted key and what is accepted: an unknown key, a wrong type, a value out
of range. Nothing in a config file is ever evaluated as code.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import os
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

# The site's own files (README "Deployment"): `companion run` without --config merges
# SITE_DIR/companion.toml over the defaults when it exists.
SITE_DIR = Path("/etc/agile-companion")
ENV_CONFIG_DIR = "AGILE_COMPANION_CONFIG_DIR"


def defaults_dir() -> Path:
    """Where the configuration defaults are: ``$AGILE_COMPANION_CONFIG_DIR`` when set (a
    replacement set of defaults), the checkout's ``config/`` when running from a source
    tree (or an editable install), else the copy installed with the package
    (``companion/defaults``, see pyproject.toml)."""
    if os.environ.get(ENV_CONFIG_DIR):
        return Path(os.environ[ENV_CONFIG_DIR])
    checkout = Path(__file__).resolve().parents[1] / "config"
    if (checkout / "companion.toml").is_file():
        return checkout
    return Path(str(importlib.resources.files(__package__) / "defaults"))


CONFIG_DIR = defaults_dir()


class ConfigError(ValueError):
    """A configuration value that cannot be accepted; the message says where and why."""


def load_toml(path: str | Path) -> dict[str, Any]:
    """The table of a TOML file. A missing or unreadable file, text that is not UTF-8 or
    not TOML, and arrays or inline tables nested too deeply for the parser (it recurses)
    or more than 4300 digits in an integer are ``ConfigError``s naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text: {e}") from None
    except ValueError as e:  # TOMLDecodeError, or an integer beyond Python's 4300 digits
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML: arrays or tables nested too deeply") from None


def _fail(source: str, key: str, msg: str) -> typing.NoReturn:
    raise ConfigError(f"{source}: key '{key}': {msg}")


def _show(value: Any) -> str:
    """``repr`` of a value for a message, cut to 60 characters (a huge string or integer
    must not flood the log; an integer beyond 4300 digits has no repr at all)."""
    try:
        text = repr(value)
    except ValueError:
        return f"<integer of {value.bit_length()} bits>"
    return text if len(text) <= 60 else f"{text[:50]}... ({len(text)} characters)"


def _check_range(value: float, rng: tuple[float, float] | None, source: str, key: str) -> None:
    if rng is None:
        return
    lo, hi = rng
    if not (lo <= value <= hi) or (isinstance(value, float) and not np.isfinite(value)):
        _fail(source, key, f"{_show(value)} is out of range, accepted [{lo}, {hi}]")


def _convert(value: Any, tp: Any, meta: typing.Mapping, source: str, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        errors = []
        for a in non_none:
            try:
                return _convert(value, a, meta, source, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            _fail(source, key, f"expected a table, got {type(value).__name__}")
        return build(tp, value, source, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            _fail(source, key, f"expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            elems = [args[0]] * len(value)
        else:
            elems = list(args)
            if len(value) != len(elems):
                _fail(source, key, f"expected {len(elems)} values, got {len(value)}")
        return tuple(_convert(v, e, meta, source, f"{key}[{i}]") for i, (v, e) in enumerate(zip(value, elems)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(source, key, f"expected a number, got {type(value).__name__} {_show(value)}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond 1.8e308
            _fail(source, key, f"{_show(value)} is out of range, accepted {meta.get('range', 'a float')}")
        _check_range(number, meta.get("range"), source, key)
        return number
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(source, key, f"expected an integer, got {type(value).__name__} {_show(value)}")
        _check_range(value, meta.get("range"), source, key)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            _fail(source, key, f"expected true or false, got {_show(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(source, key, f"expected a string, got {type(value).__name__}")
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            _fail(source, key, f"{_show(value)} is not one of {', '.join(map(str, choices))}")
        return value
    if tp is np.ndarray:
        return _number_array(value, source, key)
    if tp is Any:
        return value
    _fail(source, key, f"unsupported field type {tp!r}")


def _number_array(value: Any, source: str, key: str) -> np.ndarray:
    """A finite, rectangular float array from (nested) arrays of numbers."""
    stack = [(value, key)]
    while stack:  # not recursive: a table built in Python may nest deeper than TOML can
        v, k = stack.pop()
        if isinstance(v, (list, tuple)):
            stack.extend((x, f"{k}[{i}]") for i, x in enumerate(v))
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(source, k, f"expected a number, got {type(v).__name__} {_show(v)}")
    try:
        arr = np.array(value, dtype=float)
    except OverflowError:
        _fail(source, key, "array has a value beyond 1.8e308")
    except ValueError:
        _fail(source, key, "expected a rectangular array of numbers")
    if not np.all(np.isfinite(arr)):
        _fail(source, key, "array has non-finite values")
    return arr


def build(cls: type[T], table: dict[str, Any], source: str = "<config>", prefix: str = "") -> T:
    """Instance of dataclass ``cls`` from a TOML table; missing keys keep their defaults.
    An array field takes the shape of its default."""
    if not isinstance(table, dict):
        _fail(source, prefix or "<top>", f"expected a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            _fail(source, dotted, f"unknown key; accepted keys here: {', '.join(sorted(fields))}")
        kwargs[key] = _convert(value, hints[key], fields[key].metadata, source, dotted)
        factory = fields[key].default_factory
        if hints[key] is np.ndarray and factory is not dataclasses.MISSING:
            shape = np.shape(factory())
            if kwargs[key].shape != shape:
                _fail(source, dotted, f"expected an array of shape {shape}, got shape {kwargs[key].shape}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: table '{prefix or '<top>'}': {e}") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` -> (['a', 'b', 'c'], value) with VALUE read as a TOML value
    (numbers, booleans, arrays, quoted strings); a bare word is taken as a string."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE")
    key, raw = text.split("=", 1)
    path = [k for k in key.strip().split(".") if k]
    if not path:
        raise ConfigError(f"override {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except (ValueError, RecursionError):  # not a TOML value (see load_toml)
        value = raw.strip()
    return path, value


def apply_overrides(table: dict[str, Any], overrides: typing.Iterable[str]) -> dict[str, Any]:
    """Deep copy of ``table`` with each ``a.b=VALUE`` override set."""
    out = _deepcopy(table)
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for k in path[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {text!r}: '{k}' is not a table")
        node[path[-1]] = value
    return out


def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """Recursive merge: tables merge, any other value in ``top`` replaces ``base``'s."""
    out = _deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = _deepcopy(v)
    return out


def _deepcopy(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _deepcopy(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_deepcopy(v) for v in x]
    return x


def to_table(obj: Any) -> Any:
    """Dataclass -> plain TOML-able table (for ``--check-config`` and status queries)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_table(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_table(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
