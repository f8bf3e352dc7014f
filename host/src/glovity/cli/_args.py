"""The validation layer every command-line value passes through.

Every option that takes a value uses one of the argparse types below (a test walks the whole
command tree to hold every command, present and future, to that): numbers are finite and inside
a declared range (safety settings have an upper bound, so a typo cannot switch safety off),
vectors have their length and finite components, names and ports are non-empty text. A refused
value is one line naming the option, the value and the allowed range, exit 2
(`GlovityArgumentParser.error`). Flags that fill a config dataclass go through
`config_from_flags`, i.e. `config.from_mapping`: the dataclass's own bounds and `validate()`.

`GlovityArgumentParser` also reads negative numbers and number lists as values, not flags
(`--wrench -5,0,0,0,0,0`, `--pose -0.1,0.4,0.3,0,3.14,0`), for every option of every command.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# The FT300 tool pointing straight down in the arm's base frame, as roll, pitch, yaw (deg).
SENSOR_DOWN_RPY = (180.0, 0.0, 0.0)

DAY_S = 86_400.0
# A bounded run: 30 days is longer than any session and keeps `monotonic() + duration` finite.
MAX_DURATION_S = 30 * DAY_S

# A token that starts like a number is a value, never a flag: '-5', '-1e-3', '-.5', '-5,0,0', '-inf'.
_NUMBER_LIKE = re.compile(r"^-(\d|\.\d|inf|nan)", re.IGNORECASE)


def _mark(fn, kind: str, **info) -> None:
    """Tag an argparse type as ours, with its declared range (read by the command-tree test)."""
    fn.glovity_checked = kind
    fn.glovity_range = info


def is_checked(type_fn) -> bool:
    return getattr(type_fn, "glovity_checked", None) is not None


class GlovityArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) and negative numbers read as values."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NUMBER_LIKE

    def error(self, message: str):
        msg = message[len("argument ") :] if message.startswith("argument ") else message
        self.exit(2, f"glovity: error: {msg}; see `{self.prog} --help`\n")


# -- numbers ----------------------------------------------------------------------------------


def _num(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 1e6 and float(x).is_integer() else f"{x:g}"


def describe_range(lo: float | None, hi: float | None, unit: str = "", lo_open: bool = False) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"> {_num(lo)} and <= {_num(hi)}{u}" if lo_open else f"{_num(lo)}..{_num(hi)}{u}"
    if lo is not None:
        return f"> {_num(lo)}{u}" if lo_open else f">= {_num(lo)}{u}"
    if hi is not None:
        return f"<= {_num(hi)}{u}"
    return "any finite number"


def _parse_number(text: str, integer: bool) -> float | int:
    t = text.strip()
    if integer:
        try:
            return int(t, 0)  # also 0x50
        except ValueError:
            pass
    try:
        v = float(t)  # also 1e6 for an integer
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if integer else 'a number'}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    if integer:
        if not v.is_integer():
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
        return int(v)
    return v


def _check_range(v, text: str, lo, hi, unit: str, lo_open: bool) -> None:
    if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
        raise argparse.ArgumentTypeError(
            f"{text.strip()} is out of range (allowed: {describe_range(lo, hi, unit, lo_open)})"
        )


def number(
    lo: float | None = None,
    hi: float | None = None,
    unit: str = "",
    *,
    integer: bool = False,
    lo_open: bool = False,
) -> Callable[[str], float | int]:
    """An argparse type: a finite number (an integer with `integer`) in [lo, hi] ((lo, hi] with `lo_open`)."""

    def parse(text: str):
        try:
            v = _parse_number(text, integer)
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentTypeError(f"{exc} (allowed: {describe_range(lo, hi, unit, lo_open)})") from None
        _check_range(v, text, lo, hi, unit, lo_open)
        return v

    parse.__name__ = "integer" if integer else "number"
    _mark(parse, "number", lo=lo, hi=hi, unit=unit, integer=integer, lo_open=lo_open)
    return parse


def integer(lo: int | None = None, hi: int | None = None, unit: str = "") -> Callable[[str], int]:
    return number(lo, hi, unit, integer=True)


def duration_s(hi: float = MAX_DURATION_S) -> Callable[[str], float]:
    """A time span in seconds: > 0 (a zero, negative or NaN duration would end a run at once)."""
    return number(0.0, hi, "s", lo_open=True)


def rate_hz(lo: float, hi: float) -> Callable[[str], float]:
    return number(lo, hi, "Hz")


def one_of(values: Sequence[int] | Callable[[], Sequence[int]], unit: str = "") -> Callable[[str], int]:
    """An integer from a fixed set (e.g. the bauds a device supports); `values` may be a callable so that
    the device module holding the facts is imported only when the option is used."""

    def parse(text: str) -> int:
        allowed = sorted(values() if callable(values) else values)
        v = _parse_number(text, integer=True)
        if v not in allowed:
            u = f" {unit}" if unit else ""
            raise argparse.ArgumentTypeError(
                f"{text.strip()} is not allowed (allowed: {', '.join(str(a) for a in allowed)}{u})"
            )
        return v

    parse.__name__ = "integer"
    _mark(parse, "choice", lo=None, hi=None, unit=unit)
    return parse


def xl330_baud() -> Callable[[str], int]:
    def bauds():
        from glovity.devices.forearm import xl330

        return xl330.BAUD_TO_CODE

    return one_of(bauds, "bps")


def rh56_baud() -> Callable[[str], int]:
    def bauds():
        from glovity.devices.rh56 import codec

        return codec.BAUD_CODES.values()

    return one_of(bauds, "bps")


# -- lists and vectors --------------------------------------------------------------------------


def float_vector(
    n: int,
    what: str = "",
    lo: float | Sequence[float] | None = None,
    hi: float | Sequence[float] | None = None,
    unit: str = "",
) -> Callable[[str], list[float]]:
    """An argparse type: exactly `n` comma-separated finite numbers, each inside [lo, hi] when given
    (a scalar bound for every component, or one per component). `what` is kept for old callers:
    argparse already names the option in the error."""
    los = list(lo) if isinstance(lo, Sequence) else [lo] * n
    his = list(hi) if isinstance(hi, Sequence) else [hi] * n

    def parse(text: str) -> list[float]:
        parts = text.split(",")
        if len(parts) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {len(parts)} in {text!r}")
        vals = []
        for i, p in enumerate(parts):
            try:
                try:
                    v = _parse_number(p, integer=False)
                except argparse.ArgumentTypeError as exc:
                    raise argparse.ArgumentTypeError(
                        f"{exc} (allowed: {describe_range(los[i], his[i], unit)})"
                    ) from None
                _check_range(v, p, los[i], his[i], unit, False)
            except argparse.ArgumentTypeError as exc:
                raise argparse.ArgumentTypeError(f"component {i + 1} of {text!r}: {exc}") from None
            vals.append(v)
        return vals

    parse.__name__ = "vector"
    _mark(parse, "vector", lo=lo, hi=hi, unit=unit)
    return parse


def int_list(text: str, lo: int = 0, hi: int = 2**31 - 1) -> list[int]:
    """'1,2,3' -> [1, 2, 3]."""
    vals = []
    for p in text.split(","):
        v = _parse_number(p, integer=True)
        _check_range(v, p, lo, hi, "", False)
        vals.append(v)
    return vals


def int_list_of(lo: int, hi: int) -> Callable[[str], list[int]]:
    def parse(text: str) -> list[int]:
        return int_list(text, lo, hi)

    parse.__name__ = "integer list"
    _mark(parse, "vector", lo=lo, hi=hi, unit="")
    return parse


def bauds_list(one: Callable[[str], int]) -> Callable[[str], list[int]]:
    def parse(text: str) -> list[int]:
        return [one(p) for p in text.split(",")]

    parse.__name__ = "baud list"
    _mark(parse, "vector", lo=None, hi=None, unit="bps")
    return parse


def id_set(text: str) -> list[int]:
    """'1-4' or '1,3,7' -> ids 0..252."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                a, b = (int(v) for v in part.split("-", 1))
                ids.extend(range(a, b + 1))
            else:
                ids.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 1-4 or 1,3,7, got {text!r}") from None
    if not ids or not all(0 <= i <= 252 for i in ids):
        raise argparse.ArgumentTypeError(f"ids must be 0..252, got {text!r}")
    return ids


# -- text -----------------------------------------------------------------------------------------


def text(max_len: int = 4096) -> Callable[[str], str]:
    """Any non-empty text without control characters (ports, URLs, profile names)."""

    def parse(value: str) -> str:
        if not value.strip():
            raise argparse.ArgumentTypeError("must not be empty")
        if len(value) > max_len:
            raise argparse.ArgumentTypeError(f"longer than {max_len} characters")
        if any(ord(c) < 32 for c in value):
            raise argparse.ArgumentTypeError(f"{value!r} contains control characters")
        return value

    parse.__name__ = "text"
    _mark(parse, "text")
    return parse


PORT = text()

_IDENT = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def identifier(value: str) -> str:
    """A name used as a file name (glove id, device id): letters, digits, '_', '.', '-'; no path."""
    if not _IDENT.match(value) or ".." in value:
        raise argparse.ArgumentTypeError(
            f"{value!r} is not a valid id (1..64 letters, digits, '_', '.' or '-', not starting with '.' or '-')"
        )
    return value


def existing_file(value: str) -> str:
    """A file that exists and can be read (config files, tare files, traces)."""
    text()(value)
    p = Path(value)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{value}: no such file")
    return value


_FT300_SERIAL = re.compile(r"^[A-Z0-9]{3}-\d{1,9}$")


def ft300_serial(value: str) -> str:
    """An FT300 serial number as the sensor reports it: three letters or digits, '-', a number ('ABC-1234')."""
    if not _FT300_SERIAL.match(value) or int(value[4:]) == 0 or int(value[4:]) >= 2**32:
        raise argparse.ArgumentTypeError(f"{value!r} is not an FT300 serial number (like ABC-1234)")
    return value


_CONFIG_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


def config_key(value: str) -> str:
    if len(value) > 64 or not _CONFIG_KEY.match(value):
        raise argparse.ArgumentTypeError(f"{value!r} is not a dotted config key (like erm.watchdog_ms)")
    return value


def json_value(value: str) -> Any:
    """A JSON value (250, 1.5, true, "text", [1, 2]); NaN and Infinity are refused."""

    def refuse(const: str):
        raise ValueError(f"{const} is not a finite number")

    try:
        return json.loads(value, parse_constant=refuse)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"{value!r} is not a JSON value ({exc}); numbers as 250 or 1.5, true/false, strings in quotes: '\"text\"'"
        ) from None


def i2c_address(value: str) -> int:
    """A 7-bit I2C address a JY61P can take, 0x08..0x77 (decimal or 0x hex)."""
    try:
        v = int(value, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not an address like 0x51 (allowed: 0x08..0x77)") from None
    if not 0x08 <= v <= 0x77:
        raise argparse.ArgumentTypeError(f"{value} is out of range (allowed: 0x08..0x77)")
    return v


for _fn, _kind in (
    (int_list, "vector"),
    (id_set, "vector"),
    (identifier, "text"),
    (existing_file, "text"),
    (ft300_serial, "text"),
    (config_key, "text"),
    (json_value, "json"),
):
    _mark(_fn, _kind)
_mark(i2c_address, "number", lo=0x08, hi=0x77, integer=True)


# -- the flags every command spells the same way ------------------------------------------------------

YES_HELP = "answer every prompt: do not wait for Enter (scripts, tests)"


def add_yes(p, what: str = YES_HELP, old: str | None = None) -> None:
    """The one flag for non-interactive use, `--yes`; `old` keeps a former spelling working (hidden)."""
    p.add_argument("--yes", "-y", dest="yes", action="store_true", help=what)
    if old:
        p.add_argument(old, dest="yes", action="store_true", help=argparse.SUPPRESS)


def add_print_hz(p, default: float, what: str = "live view / JSON rate") -> None:
    """The one name for the display rate of every live command."""
    p.add_argument(
        "--print-hz", type=rate_hz(0.1, 100.0), default=default, help=f"{what}, 0.1..100 Hz (default {default:g})"
    )


def add_duration(p, what: str = "stop after this many seconds (default: until Ctrl-C)") -> None:
    p.add_argument("--duration-s", type=duration_s(), default=None, help=what)


def exit_code(problems: list[str], interrupted: bool = False) -> int:
    """The end of a command: each device that ended lost or faulted named on one line and exit 1; else 130
    after Ctrl-C/SIGTERM; else 0."""
    import sys

    for p in dict.fromkeys(problems):
        print(f"glovity: error: not recovered: {p}", file=sys.stderr)
    if problems:
        return 1
    return 130 if interrupted else 0


# -- flags that fill a config dataclass -----------------------------------------------------------


def config_from_flags(cls, where: str = "", **fields):
    """Build config dataclass `cls` from flag values through `config.from_mapping` (finiteness, the
    fields' `bounded` ranges and `validate()`); None values keep the dataclass's defaults."""
    from glovity.config import from_mapping

    return from_mapping(cls, {k: v for k, v in fields.items() if v is not None}, where)
