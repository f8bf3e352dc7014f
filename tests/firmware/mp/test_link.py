# Golden vectors and the allocation-free link, on every interpreter.
import json
from binascii import hexlify, unhexlify

import mptest
from glovefw import link as L
from glovefw import wire
from glovefw_sim.fakes import BufferTx as Capture
from glovefw_sim.fakes import NullTx as Sink

_PACKERS = {
    "STATE": wire.pack_state,
    "STATUS": wire.pack_status,
    "LOG": wire.pack_log,
    "VERSION": wire.pack_version,
    "ACK": wire.pack_ack,
    "CONFIG_VALUE": wire.pack_config_value,
    "PING": wire.pack_ping,
    "HAPTICS": wire.pack_haptics,
    "CONFIG_GET": wire.pack_config_get,
    "CONFIG_SET": wire.pack_config_set,
    "CONFIG_SAVE": wire.pack_config_save,
    "ZERO": wire.pack_zero,
    "CALIBRATE": wire.pack_calibrate,
    "SELFTEST": wire.pack_selftest,
    "REPL": wire.pack_repl,
}


def _vectors():
    with open(mptest.vectors_dir + "/frames.json") as f:
        return json.load(f)["vectors"]


class BytesRx:
    def __init__(self, data=b""):
        self.data = bytearray(data)
        self.pos = 0

    def load(self, data):
        self.data = bytearray(data)
        self.pos = 0

    def rewind(self):
        self.pos = 0

    def read_byte(self):
        if self.pos >= len(self.data):
            return -1
        b = self.data[self.pos]
        self.pos += 1
        return b


def _pack(v):
    buf = bytearray(wire.MAX_FRAME)
    args = [buf, v["seq"]] + v["args"]
    if v["text"] is not None:
        args.append(v["text"].encode())
    n = _PACKERS[v["message"]](*args)
    c = L.crc16(buf, n)
    buf[n] = c & 0xFF
    buf[n + 1] = c >> 8
    return bytes(buf[: n + 2])


def test_crc16_check_value_is_ccitt_false():
    assert L.crc16(b"123456789", 9) == 0x29B1


def test_every_golden_frame_packs_byte_for_byte_with_clamping():
    for v in _vectors():
        got = hexlify(_pack(v)).decode()
        assert got == v["frame_hex"], v["name"] + ": " + got


def test_device_frames_on_the_wire_match_golden_bytes():
    for v in _vectors():
        if v["dir"] != "device_to_host":
            continue
        cap = Capture()
        lk = L.Link(cap, BytesRx())
        lk._seq = v["seq"]
        frame = unhexlify(v["frame_hex"])
        n = len(frame) - 2
        for i in range(n):
            lk._frame[i] = frame[i]
        lk._finish(n, None)
        assert hexlify(bytes(cap.data)).decode() == v["wire_hex"], v["name"]


def test_link_send_state_matches_golden_vector():
    v = [x for x in _vectors() if x["name"] == "state_typical"][0]
    cap = Capture()
    lk = L.Link(cap, BytesRx())
    lk._seq = v["seq"]
    a = v["args"]
    lk.send_state(
        a[0],
        a[1],
        a[2],
        a[3],
        a[4],
        a[5],
        a[6],
        a[7],
        a[8],
        a[9],
        a[10],
        a[11],
        a[12],
        a[13],
        a[14],
        a[15],
        a[16],
        a[17],
        a[18],
    )
    assert hexlify(bytes(cap.data)).decode() == v["wire_hex"]


def test_host_commands_parse_from_golden_wire_bytes():
    for v in _vectors():
        if v["dir"] != "host_to_device":
            continue
        wire_bytes = unhexlify(v["wire_hex"])
        for b in wire_bytes:
            assert b != 3, v["name"] + " contains 0x03"
        lk = L.Link(Sink(), BytesRx(b"\x01garbage\x00" + wire_bytes))
        t = 0
        for _ in range(10):
            t = lk.poll()
            if t:
                break
        assert t == unhexlify(v["frame_hex"])[1], v["name"]
        assert hexlify(bytes(lk.cmd[: lk.cmd_len])).decode() == v["frame_hex"], v["name"]
        assert lk.cmd_seq == v["seq"] & 0xFFFF
        assert lk.rx_bad == 1  # the garbage chunk was counted, not acted on


def test_haptics_getters_read_the_clamped_duties():
    v = [x for x in _vectors() if x["name"] == "haptics_clamped"][0]
    frame = unhexlify(v["frame_hex"])
    assert wire.get_haptics_thumb(frame) == 0
    assert wire.get_haptics_index(frame) == 255
    assert wire.get_haptics_little(frame) == 255


def test_corrupted_command_is_never_accepted():
    v = [x for x in _vectors() if x["name"] == "haptics"][0]
    good = unhexlify(v["wire_hex"])
    for i in range(len(good) - 1):  # keep the delimiter
        for bit in range(8):
            bad = bytearray(good)
            bad[i] ^= 1 << bit
            lk = L.Link(Sink(), BytesRx(bytes(bad)))
            t = lk.poll()
            t2 = lk.poll()
            if t or t2:
                # Any accepted frame must be byte-identical to the original.
                assert hexlify(bytes(lk.cmd[: lk.cmd_len])).decode() == v["frame_hex"], (i, bit)


def test_cobs_roundtrip_lengths_0_to_300():
    src = bytearray(300)
    dst = bytearray(310)
    for n in (0, 1, 2, 253, 254, 255, 300):
        for i in range(n):
            src[i] = (i * 7) % 3  # plenty of zeros
        end = L.cobs_encode(src, n, dst, 0)
        for i in range(end):
            assert dst[i] != 0
        m = L.cobs_decode(dst, end)
        assert m == n and dst[:m] == src[:n], n


def test_send_state_allocates_nothing():
    lk = L.Link(Sink(), BytesRx())
    send = lk.send_state

    def step():
        send(123456, 2100, 1, 63, 0, 4512, 6020, 7000, -150, 2500, -1200, 2500, 1650000, 0, 128, 3, 0, 255, 250)

    step()
    mptest.assert_no_alloc(step)
    if mptest.is_micropython:
        assert mptest.alloc_bytes(step, 50) == 0


def test_command_parse_allocates_nothing():
    v = [x for x in _vectors() if x["name"] == "haptics"][0]
    rx = BytesRx(unhexlify(v["wire_hex"]) * 3)
    lk = L.Link(Sink(), rx)
    out = bytearray(1)

    def step():
        rx.rewind()
        n = 0
        t = lk.poll()
        while t:
            if t == wire.MSG_HAPTICS:
                n += wire.get_haptics_ring(lk.cmd)
            t = lk.poll()
        out[0] = n & 0xFF

    step()
    mptest.assert_no_alloc(step)
    assert lk.rx_frames == 6 and lk.rx_bad == 0


def test_heap_lock_check_catches_an_allocation():
    # Guard against a no-op check: a list allocation must be caught on MicroPython.
    if not mptest.is_micropython:
        return
    caught = False
    try:
        mptest.assert_no_alloc(lambda: [1, 2, 3])
    except MemoryError:
        caught = True
    assert caught
