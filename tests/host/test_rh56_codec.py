"""RH56 codec against an independent frame builder and the frames verified in devices.md 6.2."""

import struct

import pytest
from hypothesis import given, strategies as st

from glovity.devices.rh56 import codec as c


def ref_frame(header: bytes, hand_id: int, cmd: int, addr: int, payload: bytes) -> bytes:
    """Independent builder written from the frame description, not from the codec."""
    body = [hand_id, len(payload) + 3, cmd, addr % 256, addr // 256, *payload]
    total = 0
    for b in body:
        total += b
    return header + bytes(body) + bytes([total % 256])


def ref_int16s(values) -> bytes:
    out = b""
    for v in values:
        out += struct.pack("<h", v)
    return out


# (register, start address, values, bytes per value) straight from the register map table.
GROUPS_6X2 = [
    ("ANGLE_SET", 1486),
    ("FORCE_SET", 1498),
    ("SPEED_SET", 1522),
    ("ANGLE_ACT", 1546),
    ("FORCE_ACT", 1582),
    ("POS_SET", 1474),
    ("POS_ACT", 1534),
    ("CURRENT", 1594),
    ("CURRENT_LIMIT", 1020),
    ("DEFAULT_SPEED_SET", 1032),
    ("DEFAULT_FORCE_SET", 1044),
]
GROUPS_6X1 = [("ERROR", 1606), ("STATUS", 1612), ("TEMP", 1618)]


def test_verified_read_angle_act_frame_matches_devices_md():
    assert c.build_read_register(1, c.ANGLE_ACT) == bytes.fromhex("EB 90 01 04 11 0A 06 0C 32")


def test_verified_write_all_angles_open_frame_matches_devices_md():
    frame = c.build_write_register(1, c.ANGLE_SET, [1000] * 6)
    assert frame == bytes.fromhex("EB 90 01 0F 12 CE 05" + " E8 03" * 6 + " 77")


def test_verified_clear_error_frame_matches_devices_md():
    assert c.build_write_register(1, c.CLEAR_ERROR, [1]) == bytes.fromhex("EB 90 01 04 12 EC 03 01 07")


def test_checksum_is_low_byte_of_sum_excluding_headers():
    frame = bytes.fromhex("EB 90 01 04 11 0A 06 0C 32")
    assert c.checksum(frame[2:-1]) == frame[-1]
    assert c.checksum(bytes([0xFF, 0xFF, 0x02])) == 0x00


@pytest.mark.parametrize("name,addr", GROUPS_6X2 + GROUPS_6X1)
def test_register_group_addresses_and_sizes_match_the_register_map(name, addr):
    reg = c.REGISTERS[name]
    assert reg.addr == addr
    assert reg.count == 6
    assert reg.nbytes == (6 if (name, addr) in GROUPS_6X1 else 12)


@pytest.mark.parametrize("name,addr", GROUPS_6X2 + GROUPS_6X1)
def test_read_request_of_every_group_matches_reference_builder(name, addr):
    reg = c.REGISTERS[name]
    assert c.build_read_register(7, reg) == ref_frame(b"\xeb\x90", 7, 0x11, addr, bytes([reg.nbytes]))


@pytest.mark.parametrize("name", ["ANGLE_SET", "FORCE_SET", "SPEED_SET"])
@given(values=st.lists(st.integers(-1, 1000), min_size=6, max_size=6), hand_id=st.integers(1, 254))
def test_write_request_of_set_groups_matches_reference_builder(name, values, hand_id):
    reg = c.REGISTERS[name]
    expected = ref_frame(b"\xeb\x90", hand_id, 0x12, reg.addr, ref_int16s(values))
    assert c.build_write_register(hand_id, reg, values) == expected


@given(values=st.lists(st.integers(-32768, 32767), min_size=6, max_size=6))
def test_force_act_reply_decodes_as_signed_int16_little_endian(values):
    reply = ref_frame(b"\x90\xeb", 1, 0x11, 1582, ref_int16s(values))
    frame = c.parse_frame(reply)
    assert frame.addr == 1582 and frame.cmd == c.CMD_READ
    assert c.decode_values(c.FORCE_ACT, frame.payload) == tuple(values)


@pytest.mark.parametrize("name,addr", GROUPS_6X1)
def test_byte_groups_decode_one_byte_per_dof(name, addr):
    data = bytes([0, 1, 2, 3, 0x11, 255])
    frame = c.parse_frame(ref_frame(b"\x90\xeb", 1, 0x11, addr, data))
    assert c.decode_values(c.REGISTERS[name], frame.payload) == (0, 1, 2, 3, 0x11, 255)


def test_out_of_range_set_values_are_refused_by_the_encoder():
    with pytest.raises(ValueError, match=r"ANGLE_SET\[2\] = 1001"):
        c.encode_values(c.ANGLE_SET, [0, 0, 1001, 0, 0, 0])
    with pytest.raises(ValueError, match="read-only"):
        c.build_write_register(1, c.ANGLE_ACT, [0] * 6)


def test_parser_finds_frames_split_anywhere_and_skips_garbage():
    a = ref_frame(b"\x90\xeb", 1, 0x11, 1546, ref_int16s([1, 2, 3, 4, 5, 6]))
    b = ref_frame(b"\x90\xeb", 1, 0x12, 1486, b"\x01")
    stream = b"\x00\x90\x12" + a + b"\xeb" + b
    for cut in range(len(stream)):
        p = c.FrameParser(c.REPLY_HEADER)
        frames = p.feed(stream[:cut]) + p.feed(stream[cut:])
        assert [(f.cmd, f.addr) for f in frames] == [(0x11, 1546), (0x12, 1486)]
        assert p.dropped_bytes == 4


def test_parser_drops_and_counts_bad_checksum_frames_and_recovers():
    good = ref_frame(b"\x90\xeb", 1, 0x11, 1606, bytes(6))
    bad = good[:-1] + bytes([(good[-1] + 1) % 256])
    p = c.FrameParser(c.REPLY_HEADER)
    frames = p.feed(bad + good)
    assert len(frames) == 1 and frames[0].addr == 1606
    assert p.bad_checksums == 1


@given(st.binary(max_size=200))
def test_parser_never_returns_a_frame_whose_checksum_is_wrong(noise):
    p = c.FrameParser(c.REPLY_HEADER)
    for f in p.feed(noise):
        body = bytes([f.hand_id, len(f.payload) + 3, f.cmd, f.addr & 0xFF, f.addr >> 8]) + f.payload
        assert ref_frame(b"\x90\xeb", f.hand_id, f.cmd, f.addr, f.payload)[-1] == sum(body) % 256
        assert ref_frame(b"\x90\xeb", f.hand_id, f.cmd, f.addr, f.payload) in noise


@pytest.mark.parametrize("ack_payload", [b"\x01", b"", b"\x01\x00", ref_int16s([500] * 6)])
def test_write_ack_with_any_length_byte_is_parsed_by_its_own_length(ack_payload):
    ack = ref_frame(b"\x90\xeb", 1, 0x12, 1486, ack_payload)
    frames = c.FrameParser(c.REPLY_HEADER).feed(ack + ack)
    assert len(frames) == 2 and all(f.payload == ack_payload for f in frames)


def test_fixed_ack_length_overrides_a_wrong_length_byte():
    # A firmware that sends a 9-byte ack but with length byte 0x05 (UNCONFIRMED layout).
    body = bytes([1, 0x05, 0x12, 0xCE, 0x05, 0x01])
    ack = b"\x90\xeb" + body + bytes([sum(body) % 256])
    assert c.FrameParser(c.REPLY_HEADER).feed(ack) == []
    frames = c.FrameParser(c.REPLY_HEADER, fixed_len={0x12: 9}).feed(ack)
    assert len(frames) == 1 and frames[0].payload == b"\x01"


def test_ack_success_byte_is_checked_only_when_configured():
    ok = c.Frame(1, 0x12, 1486, b"\x01")
    nak = c.Frame(1, 0x12, 1486, b"\x00")
    assert c.ack_ok(ok) and not c.ack_ok(nak)
    assert c.ack_ok(nak, success_byte=None)
    assert c.ack_ok(c.Frame(1, 0x12, 1486, b""))
    assert not c.ack_ok(c.Frame(1, 0x11, 1486, b"\x01"))


def test_baud_register_address_comes_from_the_caller():
    assert c.build_read_register(1, c.baud_register(1001)) == ref_frame(b"\xeb\x90", 1, 0x11, 1001, b"\x01")
    assert c.build_read_register(1, c.baud_register(1002)) == ref_frame(b"\xeb\x90", 1, 0x11, 1002, b"\x01")


def test_error_bits_and_status_codes_are_described_by_name():
    assert c.describe_error(0x05) == "stall, over-current"
    assert c.describe_error(0) == "none"
    assert "unknown" in c.describe_error(0x40)
    assert c.describe_status(3) == "force reached"


def test_wire_time_matches_the_timing_budget():
    assert c.wire_time_s(20, 115200) == pytest.approx(1.74e-3, abs=0.01e-3)
    assert c.wire_time_s(9, 115200) == pytest.approx(0.78e-3, abs=0.01e-3)


# -- the reply path: a reply is acted on only when it answers the outstanding request ----------


def _angles_reply(values, hand_id=1):
    return c.build_reply(hand_id, c.CMD_READ, c.ANGLE_ACT.addr, c.encode_values(c.ANGLE_ACT, values))


@given(
    before=st.binary(max_size=80),
    after=st.binary(max_size=80),
    values=st.lists(st.integers(0, 1000), min_size=6, max_size=6),
    cut=st.integers(1, 19),
)
def test_the_matcher_returns_the_reply_to_the_request_through_garbage_and_any_split(before, after, values, cut):
    m = c.ReplyMatcher()
    m.start(c.Expect.read(1, c.ANGLE_ACT))
    reply = _angles_reply(values)
    # Replies to other requests (another register, id, command, length) come first: never returned.
    decoys = (
        c.build_reply(1, c.CMD_READ, c.FORCE_ACT.addr, bytes(12))
        + c.build_reply(7, c.CMD_READ, c.ANGLE_ACT.addr, bytes(12))
        + c.build_reply(1, c.CMD_WRITE, c.ANGLE_ACT.addr, b"\x01")
        + c.build_reply(1, c.CMD_READ, c.ANGLE_ACT.addr, bytes(10))
    )
    stream = decoys + before.replace(b"\x90\xeb", b"") + reply + after
    i = len(decoys) + len(before.replace(b"\x90\xeb", b"")) + cut
    got = [f for f in (m.feed(stream[:i]), m.feed(stream[i:])) if f is not None]
    assert len(got) == 1 and c.decode_values(c.ANGLE_ACT, got[0].payload) == tuple(values)
    assert m.mismatched["addr"] >= 1 and m.mismatched["id"] >= 1 and m.mismatched["cmd"] >= 1
    assert m.mismatched["length"] >= 1
    assert m.feed(reply) is None  # one reply per request: a second copy is not taken for the next one


def test_a_reply_with_impossible_values_is_dropped_even_with_a_good_checksum():
    m = c.ReplyMatcher()
    m.start(c.Expect.read(1, c.STATUS))
    assert m.feed(c.build_reply(1, c.CMD_READ, c.STATUS.addr, bytes([2, 2, 2, 2, 2, 200]))) is None
    assert m.mismatched["values"] == 1
    assert m.feed(c.build_reply(1, c.CMD_READ, c.STATUS.addr, bytes([2] * 6))).payload == bytes([2] * 6)


def test_a_write_ack_is_matched_by_register_and_by_the_configured_length():
    m = c.ReplyMatcher()
    m.start(c.Expect.ack(1, c.ANGLE_SET.addr, 12, ack_len=9))
    assert m.feed(c.build_reply(1, c.CMD_WRITE, c.FORCE_SET.addr, b"\x01")) is None  # another register's ack
    assert m.feed(c.build_reply(1, c.CMD_WRITE, c.ANGLE_SET.addr, b"\x01\x00")) is None  # 10 bytes, not 9
    assert m.feed(c.build_reply(1, c.CMD_WRITE, c.ANGLE_SET.addr, b"\x01")) is not None
    assert m.mismatched["addr"] == 1 and m.mismatched["length"] == 1
