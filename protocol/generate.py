#!/usr/bin/env python3
"""Generate both sides' protocol code from glove_protocol.json.

Outputs (committed; tests/protocol/test_generated.py fails when they drift):
  firmware/glovefw/wire.py          MicroPython: const ids, clamping pack_* and get_* helpers
  host/src/glovity/protocol/spec.py CPython: the spec as a Python literal + constants

Usage: python protocol/generate.py [--check]
"""

from __future__ import annotations

import json
import pprint
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SPEC_PATH = HERE / "glove_protocol.json"
FIRMWARE_OUT = REPO / "firmware" / "glovefw" / "wire.py"
HOST_OUT = REPO / "host" / "src" / "glovity" / "protocol" / "spec.py"

TYPES = {  # struct code, size, min, max
    "u8": ("B", 1, 0, 0xFF),
    "i8": ("b", 1, -0x80, 0x7F),
    "u16": ("H", 2, 0, 0xFFFF),
    "i16": ("h", 2, -0x8000, 0x7FFF),
    "u32": ("I", 4, 0, 0xFFFFFFFF),
    "i32": ("i", 4, -0x80000000, 0x7FFFFFFF),
}
SMALL_INT_MIN, SMALL_INT_MAX = -(1 << 30), (1 << 30) - 1  # ESP32 small ints: no allocation inside
HEADER_LEN = 4
CRC_LEN = 2


class SpecError(ValueError):
    pass


def load_spec(path: Path = SPEC_PATH) -> dict:
    spec = json.loads(path.read_text())
    validate(spec)
    return spec


def validate(spec: dict) -> None:
    ids, names = set(), set()
    max_frame = spec["framing"]["max_frame_bytes"]
    for m in spec["messages"]:
        where = f"message {m.get('name')}"
        if m["id"] in ids or m["name"] in names:
            raise SpecError(f"{where}: duplicate id or name")
        ids.add(m["id"])
        names.add(m["name"])
        if not 0 < m["id"] < 256:
            raise SpecError(f"{where}: id must be 1..255")
        if m["dir"] not in ("device_to_host", "host_to_device"):
            raise SpecError(f"{where}: dir must be device_to_host or host_to_device")
        size = HEADER_LEN + CRC_LEN
        fields = m["fields"]
        for i, f in enumerate(fields):
            fw = f"{where}.{f['name']}"
            if f["type"] == "text":
                if i != len(fields) - 1:
                    raise SpecError(f"{fw}: a text field must be the last field")
                size += f["max_len"]
                continue
            if f["type"] not in TYPES:
                raise SpecError(f"{fw}: unknown type {f['type']}")
            _, n, tmin, tmax = TYPES[f["type"]]
            size += n
            for k in ("unit", "scale", "min", "max"):
                if k not in f:
                    raise SpecError(f"{fw}: missing '{k}'")
            if not (tmin <= f["min"] <= f["max"] <= tmax):
                raise SpecError(f"{fw}: range {f['min']}..{f['max']} does not fit {f['type']}")
            if f["min"] < SMALL_INT_MIN or f["max"] > SMALL_INT_MAX:
                raise SpecError(f"{fw}: range must stay inside 31-bit small ints (no allocation on the ESP32)")
        if size > max_frame:
            raise SpecError(f"{where}: frame of {size} bytes exceeds max_frame_bytes {max_frame}")
    validate_enums(spec)


ENUM_KINDS = ("values", "bits", "order")


def validate_enums(spec: dict) -> None:
    """Enums: unique upper-case names and values; every field that names an enum can carry all of it."""
    enums = spec.get("enums", {})
    prefixes = set()
    for name, e in enums.items():
        where = f"enum {name}"
        kind = e.get("kind")
        if kind not in ENUM_KINDS:
            raise SpecError(f"{where}: kind must be one of {', '.join(ENUM_KINDS)}")
        if e["prefix"] in prefixes:
            raise SpecError(f"{where}: prefix {e['prefix']} is used twice")
        prefixes.add(e["prefix"])
        if kind == "order":
            vals = e["values"]
            if len(set(vals)) != len(vals) or not vals:
                raise SpecError(f"{where}: names must be unique and non-empty")
            continue
        vals = e["values"]
        if len(set(vals.values())) != len(vals):
            raise SpecError(f"{where}: duplicate value")
        for k, v in vals.items():
            if not k.isupper() or not isinstance(v, int) or v < 0:
                raise SpecError(f"{where}.{k}: names are UPPER_CASE, values non-negative integers")
            if kind == "bits" and (v & (v - 1)):
                raise SpecError(f"{where}.{k}: {v} is not a single bit")
    for m in spec["messages"]:
        for f in m["fields"]:
            ref = f.get("enum")
            if ref is None:
                continue
            fw = f"message {m['name']}.{f['name']}"
            if ref not in enums:
                raise SpecError(f"{fw}: unknown enum {ref}")
            e = enums[ref]
            if e["kind"] == "order":
                top = (1 << len(e["values"])) - 1  # a bitmask over the order
            elif e["kind"] == "bits":
                top = sum(e["values"].values())
            else:
                top = max(e["values"].values())
            if f["min"] > 0 or f["max"] < top:
                raise SpecError(f"{fw}: range {f['min']}..{f['max']} cannot carry enum {ref} (up to {top})")


def fixed_fields(m: dict) -> list[dict]:
    return [f for f in m["fields"] if f["type"] != "text"]


def text_field(m: dict) -> dict | None:
    return next((f for f in m["fields"] if f["type"] == "text"), None)


def struct_format(m: dict) -> str:
    return "<BBH" + "".join(TYPES[f["type"]][0] for f in fixed_fields(m))


def fixed_len(m: dict) -> int:
    """Frame length without text and without CRC."""
    return HEADER_LEN + sum(TYPES[f["type"]][1] for f in fixed_fields(m))


def field_offsets(m: dict) -> dict[str, int]:
    off, out = HEADER_LEN, {}
    for f in m["fields"]:
        out[f["name"]] = off
        if f["type"] != "text":
            off += TYPES[f["type"]][1]
    return out


def _getter(name: str, ftype: str, off: int) -> list[str]:
    _, n, _, _ = TYPES[ftype]
    parts = [f"buf[{off}]"] + [f"(buf[{off + k}] << {8 * k})" for k in range(1, n)]
    expr = " | ".join(parts)
    lines = [f"def {name}(buf):", f"    v = {expr}"]
    if ftype.startswith("i"):
        bits = 8 * n
        lines.append(f"    if v & {1 << (bits - 1)}:")
        lines.append(f"        v -= {1 << bits}")
    lines.append("    return v")
    return lines


def _camel(name: str) -> str:
    return "".join(p.capitalize() for p in name.split("_"))


def _fw_enums(spec: dict) -> list[str]:
    out = []
    for name, e in spec.get("enums", {}).items():
        pre = e["prefix"]
        out.append(f"# enum {name} ({e['kind']}): {e['doc']}")
        if e["kind"] == "order":
            for i, v in enumerate(e["values"]):
                out.append(f"{pre}_{v.upper()} = const({i})")
            out.append(f"{pre}_NAMES = {tuple(e['values'])!r}")
            out.append(f"{pre}_ALL = const({(1 << len(e['values'])) - 1})")
        else:
            for k, v in e["values"].items():
                out.append(f"{pre}_{k} = const({v})")
        out.append("")
    return out


def gen_firmware(spec: dict) -> str:
    v = spec["version"]
    esc = spec["framing"]["escape"]
    out = [
        "# GENERATED by protocol/generate.py from protocol/glove_protocol.json. Do not edit:",
        "# change the spec and run `make gen`; tests fail when this file drifts.",
        "#",
        "# pack_* clamp every field to the spec's range before packing, because",
        "# MicroPython's struct silently truncates out-of-range values.",
        "# get_* read a field from a decoded frame without allocating.",
        "try:",
        "    from micropython import const",
        "except ImportError:",
        "    def const(x):",
        "        return x",
        "from struct import pack_into",
        "",
        f"PROTO_MAJOR = const({v['major']})",
        f"PROTO_MINOR = const({v['minor']})",
        f"HEADER_LEN = const({HEADER_LEN})",
        f"CRC_LEN = const({CRC_LEN})",
        f"MAX_FRAME = const({spec['framing']['max_frame_bytes']})",
        f"ESC = const({esc['byte']})",
        f"ESC_XOR = const({esc['xor']})",
        f"CRC_INIT = const({spec['integrity']['init']})",
        f"CRC_POLY = const({spec['integrity']['poly']})",
    ]
    for k, val in sorted(spec.get("constants", {}).items()):
        out.append(f"{k} = const({val})")
    out.append("")
    out.extend(_fw_enums(spec))
    for m in spec["messages"]:
        out.append(f"MSG_{m['name']} = const({m['id']})")
    out.append("")
    for m in spec["messages"]:
        t = text_field(m)
        out.append(f"{m['name']}_LEN = const({fixed_len(m) + CRC_LEN})  # without text")
        if t:
            out.append(f"{m['name']}_TEXT_MAX = const({t['max_len']})")
    out.append("")
    # Which host->device messages exist and their fixed lengths: the link validates lengths.
    h2d = [m for m in spec["messages"] if m["dir"] == "host_to_device"]
    out.append("# (type, min frame length, max frame length) of every host->device message")
    rows = ", ".join(
        f"({m['id']}, {fixed_len(m) + CRC_LEN}, {fixed_len(m) + CRC_LEN + (text_field(m) or {}).get('max_len', 0)})"
        for m in h2d
    )
    out.append(f"H2D_LENGTHS = ({rows},)")
    out.append("")
    for m in spec["messages"]:
        ff = fixed_fields(m)
        t = text_field(m)
        args = ["buf", "seq"] + [f["name"] for f in ff] + (["text"] if t else [])
        out.append("")
        out.append(f"def pack_{m['name'].lower()}({', '.join(args)}):")
        out.append(f'    """{m["doc"]}. Returns the frame length before the CRC."""')
        for f in ff:
            n, lo, hi = f["name"], f["min"], f["max"]
            out.append(f"    if {n} < {lo}:")
            out.append(f"        {n} = {lo}")
            out.append(f"    elif {n} > {hi}:")
            out.append(f"        {n} = {hi}")
        vals = ", ".join([f"MSG_{m['name']}", "seq & 0xFFFF"] + [f["name"] for f in ff])
        out.append(f'    pack_into("{struct_format(m)}", buf, 0, PROTO_MAJOR, {vals})')
        if t:
            base = fixed_len(m)
            out.append("    n = len(text)")
            out.append(f"    if n > {t['max_len']}:")
            out.append(f"        n = {t['max_len']}")
            out.append(f"    buf[{base}:{base} + n] = text[:n]")
            out.append(f"    return {base} + n")
        else:
            out.append(f"    return {fixed_len(m)}")
    for m in spec["messages"]:
        offs = field_offsets(m)
        for f in fixed_fields(m):
            out.append("")
            out.append("")
            out.extend(_getter(f"get_{m['name'].lower()}_{f['name']}", f["type"], offs[f["name"]]))
    out.append("")
    return "\n".join(out)


def _host_enums(spec: dict) -> list[str]:
    out = []
    for name, e in spec.get("enums", {}).items():
        pre = e["prefix"]
        if e["kind"] == "order":
            out.append(f"# enum {name}: {e['doc']}")
            out.append(f"{pre}_NAMES = {tuple(e['values'])!r}")
            out.append("")
            continue
        base = "enum.IntFlag" if e["kind"] == "bits" else "enum.IntEnum"
        out.append("")
        out.append(f"class {_camel(name)}({base}):")
        out.append(f'    """{e["doc"]}"""')
        out.append("")
        for k, v in e["values"].items():
            out.append(f"    {k} = {v}")
        out.append("")
        texts = e.get("text", {})
        if texts:
            out.append("")
            rows = ", ".join(f"{_camel(name)}.{k}: {texts[k]!r}" for k in e["values"] if k in texts)
            out.append(f"{pre}_TEXT = {{{rows}}}")
        out.append("")
    return out


def gen_host(spec: dict) -> str:
    body = pprint.pformat(spec, width=100, sort_dicts=False)
    return "\n".join(
        [
            '"""GENERATED by protocol/generate.py from protocol/glove_protocol.json. Do not edit.',
            "",
            "Change the spec and run `make gen`; tests fail when this file drifts.",
            '"""',
            "",
            "import enum",
            "",
            f"PROTO_MAJOR = {spec['version']['major']}",
            f"PROTO_MINOR = {spec['version']['minor']}",
            "",
            *_host_enums(spec),
            f"SPEC = {body}",
            "",
        ]
    )


def outputs(spec: dict | None = None) -> dict[Path, str]:
    spec = spec or load_spec()
    return {FIRMWARE_OUT: gen_firmware(spec), HOST_OUT: gen_host(spec)}


def main(argv: list[str]) -> int:
    check = "--check" in argv
    stale = []
    for path, text in outputs().items():
        if check:
            if not path.exists() or path.read_text() != text:
                stale.append(path)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path.relative_to(REPO)}")
    if stale:
        print("stale generated files (run `make gen`): " + ", ".join(str(p.relative_to(REPO)) for p in stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
