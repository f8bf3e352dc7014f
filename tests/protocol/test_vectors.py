"""Golden vectors (protocol/vectors/frames.json) on the host codec.

The same file is checked by the firmware under CPython, the MicroPython unix
port and the WebAssembly port (tests/firmware/mp/test_link.py).
"""

import json
from pathlib import Path

import pytest

from glovity.protocol import codec

VECTORS = json.loads((Path(__file__).resolve().parents[2] / "protocol" / "vectors" / "frames.json").read_text())


@pytest.mark.parametrize("v", VECTORS["vectors"], ids=lambda v: v["name"])
def test_golden_vector_packs_and_frames_byte_for_byte(v):
    msg = codec.MESSAGES[v["message"]]
    values = dict(zip(msg.field_names, v["args"]))
    frame = codec.pack(v["message"], v["seq"], values, v["text"] or "")
    assert frame.hex() == v["frame_hex"]
    wire = codec.frame_device(frame) if v["dir"] == "device_to_host" else codec.frame_host(frame)
    assert wire.hex() == v["wire_hex"]


@pytest.mark.parametrize("v", VECTORS["vectors"], ids=lambda v: v["name"])
def test_golden_vector_decodes_to_clamped_values(v):
    msg = codec.MESSAGES[v["message"]]
    wire = bytes.fromhex(v["wire_hex"])
    if v["dir"] == "host_to_device":
        assert 0x03 not in wire
        assert wire[0] == 0 and wire[-1] == 0  # leading and trailing delimiter (protocol 1.1)
        frame = codec.unframe_host(wire)
    else:
        frame = codec.cobs.decode(wire[1:-1])
    d = codec.unpack(frame)
    assert d.seq == v["seq"] & 0xFFFF
    for f, given, got in zip(msg.fields, v["args"], d.values):
        assert got == min(f.max, max(f.min, given)), f.name
    if msg.text is not None:
        assert d.text == (v["text"] or "")[: msg.text.max_len]


def test_protocol_version_in_vectors_is_the_codec_version():
    assert VECTORS["protocol"] == [codec.PROTO_MAJOR, codec.PROTO_MINOR]


def test_every_single_bit_flip_of_every_golden_frame_is_rejected_or_harmless():
    for v in VECTORS["vectors"]:
        if v["dir"] != "device_to_host":
            continue
        wire = bytes.fromhex(v["wire_hex"])
        for i in range(len(wire)):
            for bit in range(8):
                bad = bytearray(wire)
                bad[i] ^= 1 << bit
                out = codec.StreamDecoder().feed(bytes(bad))
                for d in out:
                    assert codec.pack(d.name, d.seq, d.as_dict(), d.text or "").hex() == v["frame_hex"], (
                        v["name"],
                        i,
                        bit,
                    )
