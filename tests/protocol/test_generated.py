"""Both sides' codecs come from protocol/glove_protocol.json and must not drift from it."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _generator():
    spec = importlib.util.spec_from_file_location("protocol_generate", REPO / "protocol" / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generated_firmware_and_host_code_match_the_spec():
    gen = _generator()
    for path, text in gen.outputs().items():
        assert path.read_text() == text, f"{path} drifted from protocol/glove_protocol.json; run `make gen`"


def test_host_codec_layout_follows_the_spec():
    from glovity.protocol import codec

    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    assert codec.PROTO_MAJOR == spec["version"]["major"]
    for m in spec["messages"]:
        msg = codec.MESSAGES[m["name"]]
        assert msg.id == m["id"]
        fixed = [f for f in m["fields"] if f["type"] != "text"]
        assert [f.name for f in msg.fields] == [f["name"] for f in fixed]
        assert [(f.min, f.max, f.scale) for f in msg.fields] == [(f["min"], f["max"], f["scale"]) for f in fixed]


def test_firmware_wire_module_follows_the_spec():
    sys.path.insert(0, str(REPO / "firmware"))
    from glovefw import wire

    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    assert wire.PROTO_MAJOR == spec["version"]["major"]
    for m in spec["messages"]:
        assert getattr(wire, "MSG_" + m["name"]) == m["id"]


def test_generator_rejects_ranges_that_would_allocate_on_the_esp32():
    gen = _generator()
    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    spec["messages"][0]["fields"][0]["max"] = 2**31 - 1  # u32 t_us beyond small ints
    with pytest.raises(gen.SpecError, match="small ints"):
        gen.validate(spec)


def test_generator_rejects_a_text_field_that_is_not_last():
    gen = _generator()
    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    log = next(m for m in spec["messages"] if m["name"] == "LOG")
    log["fields"].reverse()
    with pytest.raises(gen.SpecError, match="last field"):
        gen.validate(spec)


def enum_disagreements(spec: dict, wire, host_spec) -> list[str]:
    """Where an enum of `spec` and a generated module (firmware wire.py, host spec.py) differ."""
    bad = []
    for name, e in spec.get("enums", {}).items():
        pre = e["prefix"]
        if e["kind"] == "order":
            names = tuple(e["values"])
            if getattr(wire, f"{pre}_NAMES", None) != names:
                bad.append(f"wire.{pre}_NAMES != {names}")
            for i, n in enumerate(names):
                if getattr(wire, f"{pre}_{n.upper()}", None) != i:
                    bad.append(f"wire.{pre}_{n.upper()} != {i}")
            if getattr(wire, f"{pre}_ALL", None) != (1 << len(names)) - 1:
                bad.append(f"wire.{pre}_ALL")
            if getattr(host_spec, f"{pre}_NAMES", None) != names:
                bad.append(f"spec.{pre}_NAMES != {names}")
            continue
        values = e["values"]
        fw = {k[len(pre) + 1 :]: v for k, v in vars(wire).items() if k.startswith(pre + "_")}
        if fw != values:
            bad.append(f"wire {pre}_*: {fw} != spec {values}")
        cls = getattr(host_spec, "".join(p.capitalize() for p in name.split("_")), None)
        host = {m.name: m.value for m in cls} if cls is not None else None
        if host != values:
            bad.append(f"spec.py enum {name}: {host} != spec {values}")
    return bad


def test_every_enum_of_the_spec_is_generated_identically_into_both_codecs():
    sys.path.insert(0, str(REPO / "firmware"))
    from glovefw import wire

    from glovity.protocol import spec as host_spec

    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    assert set(spec["enums"]) >= {"result", "state_flag", "status_reason", "imu", "erm"}
    assert enum_disagreements(spec, wire, host_spec) == []


@pytest.mark.parametrize(
    "change",
    [
        lambda s: s["enums"]["result"]["values"].__setitem__("BUSY", 9),
        lambda s: s["enums"]["result"]["values"].__setitem__("TOO_LATE", 6),
        lambda s: s["enums"]["state_flag"]["values"].pop("HALL_RANGE"),
        lambda s: s["enums"]["imu"]["values"].reverse(),
        lambda s: s["enums"]["erm"]["values"].append("palm"),
        lambda s: s["enums"]["status_reason"]["values"].__setitem__("BOOT", 7),
    ],
    ids=["value changed", "value added", "bit removed", "order swapped", "name added", "reason renumbered"],
)
def test_the_drift_check_fails_when_an_enum_in_the_spec_and_a_generated_side_disagree(change):
    sys.path.insert(0, str(REPO / "firmware"))
    from glovefw import wire

    from glovity.protocol import spec as host_spec

    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    change(spec)
    assert enum_disagreements(spec, wire, host_spec), "the check passed although the spec changed"
    gen = _generator()
    try:
        gen.validate(spec)
    except gen.SpecError:
        return  # the generator refuses the change outright
    # else the committed files no longer match what the generator makes of the changed spec
    assert any(path.read_text() != text for path, text in gen.outputs(spec).items())


def test_generator_refuses_a_field_that_cannot_carry_its_enum():
    gen = _generator()
    spec = json.loads((REPO / "protocol" / "glove_protocol.json").read_text())
    spec["enums"]["result"]["values"]["TOO_LATE"] = 6  # ACK.result max is 5
    with pytest.raises(gen.SpecError, match="cannot carry enum result"):
        gen.validate(spec)


def test_no_hand_written_copies_of_the_spec_enums_in_the_firmware_or_the_link():
    """The result codes, flag bits, status reasons and IMU/ERM order live in the spec only."""
    import re

    files = [
        REPO / "firmware/glovefw/config.py",
        REPO / "firmware/glovefw/app.py",
        REPO / "firmware/glovefw/board.py",
        REPO / "host/src/glovity/devices/glove/link.py",
    ]
    pattern = re.compile(
        r"^\s*(OK|BAD_ARGUMENT|UNKNOWN_KEY|FAILED|RES_\w+|FLAG_\w+|STATUS_(BOOT|REQUEST|RESTART)|IMU_NAMES|"
        r"IMUS|ERMS|_ERM_NAMES|ERM_PINS|RESULTS)\s*=\s*(const\()?[({]?\s*[\d\"']",
        re.M,
    )
    found = [f"{f.name}: {m.group(0).strip()}" for f in files for m in pattern.finditer(f.read_text())]
    assert found == [], found
