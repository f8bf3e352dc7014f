"""Property tests of the glove protocol on the host codec and on the firmware's
own COBS/CRC/link code (imported on CPython here; the same checks run on the
MicroPython ports in test_props_on_micropython.py)."""

import binascii

from cobs import cobs
from hypothesis import assume, given
from hypothesis import strategies as st

from glovefw import link as fw
from glovity.protocol import codec

DEVICE_MSGS = [m for m in codec.MESSAGES.values() if m.dir == "device_to_host"]
HOST_MSGS = [m for m in codec.MESSAGES.values() if m.dir == "host_to_device"]


ALL_MSGS = tuple(codec.MESSAGES.values())


@st.composite
def messages(draw, pool=ALL_MSGS):
    msg = draw(st.sampled_from(pool))
    values = {f.name: draw(st.integers(f.min, f.max)) for f in msg.fields}
    text = ""
    if msg.text is not None:
        text = draw(st.text(st.characters(codec=("ascii")), max_size=msg.text.max_len))
    seq = draw(st.integers(0, 0xFFFF))
    return msg, seq, values, text


@given(messages())
def test_every_message_round_trips_through_its_wire_framing(m):
    msg, seq, values, text = m
    frame = codec.pack(msg.name, seq, values, text)
    wire = codec.frame_device(frame) if msg.dir == "device_to_host" else codec.frame_host(frame)
    if msg.dir == "host_to_device":
        assert 0x03 not in wire  # never a Ctrl-C for the MicroPython REPL
        assert wire[0] == 0 and wire[-1] == 0  # 0x00 on both sides since protocol 1.1
        frame2 = codec.unframe_host(wire)
        d = codec.unpack(frame2)
    else:
        [d] = codec.StreamDecoder().feed(wire)
    assert d.name == msg.name and d.seq == seq
    assert d.as_dict() == {**values, **({msg.text.name: text} if msg.text else {})}


@given(st.binary(max_size=600))
def test_firmware_cobs_encoder_agrees_with_the_cobs_package(data):
    dst = bytearray(len(data) + len(data) // 254 + 2)
    end = fw.cobs_encode(data, len(data), dst, 0)
    assert bytes(dst[:end]) == cobs.encode(data)


@given(st.binary(max_size=600))
def test_firmware_cobs_decoder_inverts_the_cobs_package(data):
    enc = bytearray(cobs.encode(data))
    n = fw.cobs_decode(enc, len(enc))
    assert bytes(enc[:n]) == data


@st.composite
def _encodings_with_a_zero(draw):
    """A valid COBS encoding with one byte set to 0x00: the case that used to be exempt
    (a raw 0x00 is a delimiter, but an escaped one, ESC 0x20, reaches the firmware's decoder)."""
    enc = bytearray(cobs.encode(draw(st.binary(max_size=300))))
    enc[draw(st.integers(0, len(enc) - 1))] = 0
    return bytes(enc)


@given(st.binary(max_size=300) | _encodings_with_a_zero())
def test_firmware_cobs_decoder_never_raises_and_agrees_on_validity(data):
    buf = bytearray(data)
    n = fw.cobs_decode(buf, len(buf))
    try:
        ref = cobs.decode(data)
    except cobs.DecodeError:
        ref = None
    if ref is None:
        assert n == -1, f"the firmware accepted {data.hex()} which the cobs package refuses"
    else:
        assert n >= 0 and bytes(buf[:n]) == ref


@given(st.binary(max_size=300))
def test_firmware_crc_matches_binascii_crc_hqx(data):
    assert fw.crc16(data, len(data)) == binascii.crc_hqx(data, 0xFFFF)


@given(
    st.lists(messages(tuple(DEVICE_MSGS)), min_size=1, max_size=12),
    st.lists(st.binary(max_size=80), min_size=13, max_size=13),
    st.lists(st.integers(1, 64), min_size=1, max_size=8),
)
def test_garbage_between_frames_never_costs_an_untouched_frame(msgs, garbage, chunk_sizes):
    # Garbage alone must not decode to anything (a random valid CRC frame is
    # possible in principle, so such draws are skipped rather than miscounted).
    assume(not codec.StreamDecoder().feed(b"\x00" + b"".join(garbage) + b"\x00"))
    stream = bytearray()
    for (msg, seq, values, text), g in zip(msgs, garbage):
        stream += g
        stream += codec.frame_device(codec.pack(msg.name, seq, values, text))
    stream += garbage[-1]
    dec = codec.StreamDecoder()
    out = []
    i = k = 0
    while i < len(stream):  # arbitrary chunking, as a serial port delivers
        n = chunk_sizes[k % len(chunk_sizes)]
        out += dec.feed(bytes(stream[i : i + n]))
        i += n
        k += 1
    assert [(d.name, d.seq, d.as_dict()) for d in out] == [
        (m.name, s, {**v, **({m.text.name: t} if m.text else {})}) for m, s, v, t in msgs
    ]


@given(messages(), st.data())
def test_flipping_any_bit_never_yields_a_different_accepted_frame(m, data):
    msg, seq, values, text = m
    frame = codec.pack(msg.name, seq, values, text)
    wire = bytearray(codec.frame_device(frame))
    i = data.draw(st.integers(0, len(wire) - 1))
    bit = data.draw(st.integers(0, 7))
    wire[i] ^= 1 << bit
    for d in codec.StreamDecoder().feed(bytes(wire)):
        assert codec.pack(d.name, d.seq, d.as_dict(), d.text or "") == frame


@given(st.binary(max_size=2000), st.integers(1, 300))
def test_host_stream_decoder_never_raises_on_any_input(data, chunk):
    dec = codec.StreamDecoder()
    for i in range(0, len(data), chunk):
        for d in dec.feed(data[i : i + chunk]):
            assert d.msg.name in codec.MESSAGES


@given(st.binary(max_size=2000))
def test_firmware_command_parser_never_raises_and_only_accepts_valid_frames(data):
    class Rx:
        def __init__(self, b):
            self.b, self.i = b, 0

        def read_byte(self):
            if self.i >= len(self.b):
                return -1
            self.i += 1
            return self.b[self.i - 1]

    class Sink:
        def write(self, mv):
            return len(mv)

    lk = fw.Link(Sink(), Rx(data))
    for _ in range(len(data) + 1):
        t = lk.poll()
        if t:
            frame = bytes(lk.cmd[: lk.cmd_len])
            d = codec.unpack(frame)  # raises if the firmware accepted something invalid
            assert d.msg.dir == "host_to_device"


@given(st.integers(0, (1 << 30) - 1), st.lists(st.integers(0, (1 << 29) - 1), max_size=50))
def test_tick_unwrapping_recovers_true_elapsed_time_across_the_2_30_wrap(start, steps):
    raw, true, u = start, start, codec.unwrap_ticks(None, start)
    for s in steps:  # each step below half the wrap period, as ticks_diff requires
        raw = (raw + s) % (1 << 30)
        true += s
        u = codec.unwrap_ticks(u, raw)
        assert u == true
