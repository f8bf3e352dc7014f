"""Protocol 2.0 codec against the verified frames of the facts sheet and against the SDK's own code."""

import struct

import pytest
from hypothesis import given, settings, strategies as st

from glovity.devices.forearm import protocol2 as p2


def h(s: str) -> bytes:
    return bytes.fromhex(s)


def test_crc_is_crc16_umts_check_value():
    assert p2.crc16(b"123456789") == 0xFEE8


@pytest.mark.parametrize(
    "frame, crc",
    [
        ("FF FF FD 00 01 03 00 01", "19 4E"),  # ping id 1
        ("FF FF FD 00 01 07 00 02 84 00 04 00", "1D 15"),  # read id 1, addr 132, len 4
        ("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00", "82 87"),  # sync write
    ],
)
def test_crc_matches_the_verified_example_frames(frame, crc):
    assert struct.pack("<H", p2.crc16(h(frame))) == h(crc)


def test_ping_instruction_is_byte_exact():
    assert p2.build_instruction(1, p2.INST_PING) == h("FF FF FD 00 01 03 00 01 19 4E")


def test_read_instruction_is_byte_exact():
    assert p2.build_instruction(1, p2.INST_READ, p2.read_params(132, 4)) == h(
        "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"
    )


def test_sync_write_instruction_is_byte_exact():
    params = p2.sync_write_params(116, 4, {1: struct.pack("<i", 150), 2: struct.pack("<i", 170)})
    assert p2.build_instruction(p2.BROADCAST_ID, p2.INST_SYNC_WRITE, params) == h(
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87"
    )


def test_ping_status_of_the_example_parses_to_model_and_firmware():
    pkt = p2.parse_packet(h("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"))
    assert pkt.is_status and pkt.packet_id == 1 and pkt.error == 0
    model, fw = struct.unpack("<HB", pkt.params)
    assert (model, fw) == (1030, 38)


def test_stuffing_inserts_fd_after_each_header_sequence():
    assert p2.stuff(h("01 FF FF FD 02")) == h("01 FF FF FD FD 02")
    assert p2.stuff(h("FF FF FF FD")) == h("FF FF FF FD FD")
    assert p2.destuff(h("01 FF FF FD FD 02")) == h("01 FF FF FD 02")


@given(st.binary(max_size=64).map(lambda b: b.replace(b"\x00", b"\xff")))
def test_stuffing_round_trips_and_leaves_no_header_inside(data):
    s = p2.stuff(data)
    assert p2.destuff(s) == data
    # after stuffing, every FF FF FD inside the data is followed by FD
    i = s.find(p2.HEADER)
    while i >= 0:
        assert s[i + 3 : i + 4] == b"\xfd"
        i = s.find(p2.HEADER, i + 1)


@given(st.binary(max_size=40), st.integers(0, 252))
def test_stuffing_and_crc_equal_the_sdk_packet_handler(params, dxl_id):
    """Independent check: dynamixel-sdk builds the same bytes for an arbitrary write packet."""
    from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

    ph = Protocol2PacketHandler()
    body = bytes((p2.INST_WRITE,)) + params
    pkt = [0xFF, 0xFF, 0xFD, 0x00, dxl_id, (len(body) + 2) & 0xFF, (len(body) + 2) >> 8] + list(body) + [0, 0]
    pkt = ph.addStuffing(pkt)
    total = (pkt[5] | pkt[6] << 8) + 7
    crc = ph.updateCRC(0, pkt, total - 2)
    sdk_bytes = bytes(pkt[: total - 2]) + struct.pack("<H", crc)
    assert p2.build_instruction(dxl_id, p2.INST_WRITE, params) == sdk_bytes


@given(st.binary(max_size=40), st.integers(0, 252), st.integers(0, 255), st.lists(st.integers(1, 9), max_size=6))
def test_status_round_trips_through_the_streaming_parser_in_any_chunking(params, dxl_id, err, cuts):
    wire = b"\x00\xff\x17" + p2.build_status(dxl_id, err, params) + p2.build_instruction(dxl_id, p2.INST_PING)
    parser = p2.PacketParser()
    got = []
    i = 0
    for c in cuts:
        got += parser.feed(wire[i : i + c])
        i += c
    got += parser.feed(wire[i:])
    assert [(g.packet_id, g.instruction) for g in got] == [(dxl_id, p2.INST_STATUS), (dxl_id, p2.INST_PING)]
    assert got[0].params == params and got[0].error == err
    assert parser.crc_errors == 0


def test_bad_crc_is_dropped_and_counted_and_the_next_packet_still_parses():
    good = p2.build_status(3, 0, b"\x01\x02")
    bad = bytearray(good)
    bad[-3] ^= 0x40
    parser = p2.PacketParser()
    got = parser.feed(bytes(bad) + good)
    assert parser.crc_errors == 1
    assert [(g.packet_id, g.params) for g in got] == [(3, b"\x01\x02")]


def test_fast_sync_read_reply_layout_and_running_crc():
    blocks = [(0, 1, b"\x10\x20"), (0x80, 2, b"\x30\x40")]
    pkt = p2.build_fast_sync_read_status(blocks)
    # header, id FE, LEN = 1 + n * (len + 4), instruction 0x55
    assert pkt[:8] == h("FF FF FD 00 FE") + struct.pack("<H", 1 + 2 * 6) + b"\x55"
    # first block CRC is the CRC of every byte before it; the last is the packet CRC
    first_end = 8 + 4
    assert struct.unpack_from("<H", pkt, first_end)[0] == p2.crc16(pkt[:first_end])
    assert struct.unpack_from("<H", pkt, len(pkt) - 2)[0] == p2.crc16(pkt[:-2])
    (parsed,) = p2.PacketParser().feed(pkt)
    assert p2.parse_fast_sync_read_params(parsed.params, 2) == blocks


def test_sync_write_params_round_trip_and_reject_bad_lengths():
    params = p2.sync_write_params(116, 4, [(1, b"\x01\x02\x03\x04"), (7, b"\xff\xff\xfd\x00")])
    assert p2.parse_sync_write_params(params) == (116, 4, [(1, b"\x01\x02\x03\x04"), (7, b"\xff\xff\xfd\x00")])
    with pytest.raises(ValueError):
        p2.parse_sync_write_params(params[:-1])
    with pytest.raises(ValueError):
        p2.sync_write_params(116, 4, {1: b"\x00"})


def test_error_text_names_the_error_and_the_alert_bit():
    assert p2.error_text(0x87) == "Access Error + Alert"
    assert p2.error_text(0x80) == "Alert"
    assert p2.error_text(0x06) == "Data Limit Error"


def _reference_parse(data: bytes) -> tuple[list, int, int]:
    """The previous algorithm, a CRC over each candidate's own bytes: (packets, crc_errors, dropped)."""
    buf, out, crc_errors, dropped = bytearray(data), [], 0, 0
    while True:
        idx = p2.PacketParser._find_header(buf)
        if idx < 0:
            keep = 2 if buf[-2:] == p2.HEADER[:2] else 1 if buf[-1:] == p2.HEADER[:1] else 0
            dropped += len(buf) - keep
            return out, crc_errors, dropped
        dropped += idx
        del buf[:idx]
        if len(buf) < 7:
            return out, crc_errors, dropped
        length = buf[5] | (buf[6] << 8)
        if buf[3] != 0 or length < 3 or length > p2.MAX_LENGTH:
            dropped += 1
            del buf[:1]
            continue
        if len(buf) < 7 + length:
            return out, crc_errors, dropped
        pkt = bytes(buf[: 7 + length])
        if p2.crc16(pkt[:-2]) != pkt[-2] | (pkt[-1] << 8):
            crc_errors += 1
            dropped += 1
            del buf[:1]
            continue
        del buf[: 7 + length]
        out.append(p2.parse_packet(pkt))


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=40),
            st.builds(lambda i, d: p2.build_status(i, 0, d), st.integers(0, 252), st.binary(max_size=30)),
            st.builds(  # a false header: plausible reserved byte and length, then anything
                lambda i, n, tail: b"\xff\xff\xfd\x00" + bytes([i]) + n.to_bytes(2, "little") + tail,
                st.integers(0, 255),
                st.integers(0, 1100),
                st.binary(max_size=20),
            ),
        ),
        max_size=12,
    ),
    st.lists(st.integers(1, 64), min_size=1, max_size=8),
)
def test_the_linear_time_parser_finds_exactly_what_a_crc_over_every_candidate_finds(parts, cuts):
    """Regression (issue 9): garbage full of false headers slowed the parser to 0.14 MB/s. The running-CRC
    parser must accept, refuse and count exactly as the straightforward one, in any chunking."""
    data = b"".join(parts)
    want, want_crc, want_dropped = _reference_parse(data)
    parser = p2.PacketParser()
    got, i, k = [], 0, 0
    while i < len(data):
        n = cuts[k % len(cuts)]
        got += parser.feed(data[i : i + n])
        i, k = i + n, k + 1
    assert got == want
    assert parser.crc_errors == want_crc and parser.dropped_bytes == want_dropped
