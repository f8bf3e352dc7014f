"""Config dataclasses from files, with errors that name the field.

Configs are plain dataclasses. `from_mapping` builds one from a dict (parsed
from JSON or TOML), checking every field against its annotation, so a typo or a
wrong type is reported as e.g. ``wrench.kappa_fx_deg_per_n: expected a number, got 'x'``.

Every number must be finite. A field declared with `bounded(default, lo, hi)`
carries its allowed range (and unit) in its metadata; `check_fields` enforces
it, and `from_mapping` calls it, so a config file, a CLI flag that fills a
dataclass, and code that builds one directly all go through the same check.
Safety settings (staleness budgets, ramp times, servo ranges, duties) are
declared with an upper bound too, so a typo cannot switch the safety off.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from glovity.errors import ConfigError

T = TypeVar("T")

# Nesting deeper than this in a config file is refused (a crafted file must not exhaust the stack).
MAX_DEPTH = 32


def bounded(default: Any, lo: float | None = None, hi: float | None = None, unit: str = "", **kwargs) -> Any:
    """A dataclass field with an allowed closed range [lo, hi] (None: open on that side) and a unit."""
    md = dict(kwargs.pop("metadata", {}) or {})
    md["range"] = (lo, hi)
    md["unit"] = unit
    if callable(default) and not isinstance(default, (int, float)):
        return dataclasses.field(default_factory=default, metadata=md, **kwargs)
    return dataclasses.field(default=default, metadata=md, **kwargs)


def short_repr(value: Any, limit: int = 40) -> str:
    """repr() cut to `limit` characters, so a pathological value cannot flood an error message."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _describe_range(lo, hi, unit: str) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"{lo:g}..{hi:g}{u}"
    if lo is not None:
        return f">= {lo:g}{u}"
    return f"<= {hi:g}{u}"


def check_number(value: Any, where: str, lo: float | None = None, hi: float | None = None, unit: str = "") -> None:
    """Finite, and inside [lo, hi] when given; else a ConfigError naming `where`, the value and the range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{where}: {short_repr(value)} is out of range (allowed: {_describe_range(lo, hi, unit)})")


def check_fields(obj: Any, where: str = "") -> None:
    """Check every number of dataclass `obj` (and nested lists/tuples/dicts of numbers) for finiteness
    and its `bounded` range. Nested dataclasses are checked too."""
    prefix = f"{where}." if where else ""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name, None)
        lo, hi = f.metadata.get("range", (None, None))
        unit = f.metadata.get("unit", "")
        _check_tree(value, f"{prefix}{f.name}", lo, hi, unit, 0)


def _check_tree(value: Any, where: str, lo, hi, unit: str, depth: int) -> None:
    if depth > MAX_DEPTH:
        raise ConfigError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        check_fields(value, where)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_tree(v, f"{where}[{i}]", lo, hi, unit, depth + 1)
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_tree(v, f"{where}.{k}", lo, hi, unit, depth + 1)
    else:
        check_number(value, where, lo, hi, unit)


def load_file(path: str | Path) -> dict:
    """Read a JSON or TOML file into a dict; any problem is a ConfigError naming the file."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file {p}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {p} is not UTF-8 text (byte {exc.start}): is it the right file?") from exc
    kind = "TOML" if p.suffix == ".toml" else "JSON"
    try:
        data = tomllib.loads(text) if kind == "TOML" else json.loads(text)
    except RecursionError:
        raise ConfigError(f"config file {p}: nested too deeply to be a config") from None
    except (ValueError, OverflowError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"config file {p} is not valid {kind}: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p}: the top level must be a table/object, got {type(data).__name__}")
    _check_depth(data, str(p), 0)
    return data


def _check_depth(value: Any, where: str, depth: int) -> None:
    if depth > MAX_DEPTH:
        raise ConfigError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, dict):
        for v in value.values():
            _check_depth(v, where, depth + 1)
    elif isinstance(value, list):
        for v in value:
            _check_depth(v, where, depth + 1)


def _check(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table/object, got {value!r}")
        return from_mapping(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_check(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        out = [_check(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table/object, got {value!r}")
        vt = args[1] if len(args) == 2 else Any
        return {k: _check(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            out = float(value)
        except OverflowError:
            raise ConfigError(f"{where}: {short_repr(value)} is too large for a number") from None
        if not math.isfinite(out):
            raise ConfigError(f"{where}: must be a finite number, got {value!r}")
        return out
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: expected {getattr(tp, '__name__', tp)}, got {value!r}")


def from_mapping(cls: type[T], data: dict, where: str = "") -> T:
    """Build dataclass `cls` from `data`, validating every field; unknown keys are errors."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a table/object, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(f"unknown config field {prefix}{unknown[0]} (valid fields: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in data.items():
        path = f"{where}.{name}" if where else name
        kwargs[name] = _check(value, hints[name], path)
    try:
        obj = cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from exc
    except ConfigError as exc:  # raised by a __post_init__ check
        raise ConfigError(f"{where + '.' if where else ''}{exc}") from exc
    check_fields(obj, where)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as exc:
            raise ConfigError(f"{where + '.' if where else ''}{exc}") from exc
    return obj


def to_mapping(obj: Any) -> Any:
    """Dataclass (nested) -> plain dict/list for JSON."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def load(cls: type[T], path: str | Path, section: str | None = None, section_optional: bool = False) -> T:
    """Load `cls` from a JSON/TOML file (optionally one top-level section).

    A missing `section` is an error naming the file and the sections it has,
    unless `section_optional` (then `cls`'s defaults are used).
    """
    data = load_file(path)
    if section is not None:
        if section not in data:
            if not section_optional:
                have = ", ".join(sorted(data)) or "none"
                raise ConfigError(f"{path}: no [{section}] section (sections in the file: {have})")
            data = {}
        else:
            data = data[section]
    try:
        return from_mapping(cls, data, section or "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
