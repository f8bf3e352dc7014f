"""Protocol properties checked on the real MicroPython interpreters.

Hypothesis draws batches of cases on CPython; each batch is handed to the
compiled firmware (mpy-cross -march=xtensawin) running on the unix port and
on the 32-bit WebAssembly port, and the results are compared with the host
codec and the `cobs` package.
"""

import json

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

import run_mp
from glovity.protocol import codec

INTERPS = ["unix", "wasm"]

_COBS_SCRIPT = """
import json
from binascii import hexlify, unhexlify
from glovefw import link as L
cases = json.load(open('cases.json'))
out = []
for h in cases:
    src = unhexlify(h)
    dst = bytearray(len(src) + len(src) // 254 + 2)
    end = L.cobs_encode(src, len(src), dst, 0)
    enc = bytes(dst[:end])
    buf = bytearray(enc)
    m = L.cobs_decode(buf, len(buf))
    out.append([hexlify(enc).decode(), hexlify(bytes(buf[:m])).decode(), L.crc16(src, len(src))])
print('RESULT' + json.dumps(out))
"""

_PARSE_SCRIPT = """
import json
from binascii import hexlify, unhexlify
from glovefw import link as L
class Rx:
    def __init__(self, b):
        self.b = b
        self.i = 0
    def read_byte(self):
        if self.i >= len(self.b):
            return -1
        self.i += 1
        return self.b[self.i - 1]
class Sink:
    def write(self, mv):
        return len(mv)
cases = json.load(open('cases.json'))
out = []
for h in cases:
    data = unhexlify(h)
    lk = L.Link(Sink(), Rx(data))
    got = []
    for _ in range(len(data) + 1):
        t = lk.poll()
        if t:
            got.append(hexlify(bytes(lk.cmd[:lk.cmd_len])).decode())
    out.append(got)
print('RESULT' + json.dumps(out))
"""


def _run(script, interp, lib, cases):
    res = run_mp.run_code(script, interp, lib, {"cases.json": json.dumps(cases).encode()}, timeout_s=120)
    line = next((l for l in res.stdout.splitlines() if l.startswith("RESULT")), None)
    assert line, f"{interp} failed:\n{res.stdout}\n{res.stderr}"
    return json.loads(line[6:])


@pytest.mark.micropython
@pytest.mark.parametrize("interp", INTERPS)
@settings(max_examples=4, deadline=None)
@given(batch=st.lists(st.binary(max_size=520), min_size=40, max_size=40))
def test_firmware_cobs_and_crc_agree_with_reference_on_micropython(interp, compiled_lib, batch):
    got = _run(_COBS_SCRIPT, interp, compiled_lib, [b.hex() for b in batch])
    for data, (enc, dec, crc) in zip(batch, got):
        assert bytes.fromhex(enc) == cobs.encode(data)
        assert bytes.fromhex(dec) == data
        assert crc == codec.crc16(data)


host_cmds = st.sampled_from([m for m in codec.MESSAGES.values() if m.dir == "host_to_device"]).flatmap(
    lambda m: st.tuples(
        st.just(m),
        st.integers(0, 0xFFFF),
        st.fixed_dictionaries({f.name: st.integers(f.min, f.max) for f in m.fields}),
        st.text(st.characters(codec="ascii"), max_size=m.text.max_len) if m.text else st.just(""),
    )
)


@pytest.mark.micropython
@pytest.mark.parametrize("interp", INTERPS)
@settings(max_examples=4, deadline=None)
@given(
    cmds=st.lists(host_cmds, min_size=30, max_size=30), noise=st.lists(st.binary(max_size=40), min_size=30, max_size=30)
)
def test_firmware_accepts_every_valid_command_and_nothing_else_on_micropython(interp, compiled_lib, cmds, noise):
    # Case k: noise, then a 0x00 (ends any partial garbage), then a valid command.
    cases, frames = [], []
    for (m, seq, values, text), junk in zip(cmds, noise):
        frame = codec.pack(m.name, seq, values, text)
        frames.append(frame)
        cases.append((junk + b"\x00" + codec.frame_host(frame)).hex())
    got = _run(_PARSE_SCRIPT, interp, compiled_lib, cases)
    for frame, accepted in zip(frames, got):
        assert accepted, "valid command not accepted"
        assert bytes.fromhex(accepted[-1]) == frame
        for extra in accepted[:-1]:  # anything else accepted must itself be a valid command
            assert codec.unpack(bytes.fromhex(extra)).msg.dir == "host_to_device"


@pytest.mark.micropython
@pytest.mark.parametrize("interp", INTERPS)
@settings(max_examples=3, deadline=None)
@given(batch=st.lists(st.binary(max_size=400), min_size=40, max_size=40))
def test_firmware_parser_survives_arbitrary_bytes_on_micropython(interp, compiled_lib, batch):
    got = _run(_PARSE_SCRIPT, interp, compiled_lib, [b.hex() for b in batch])
    assert len(got) == len(batch)
    for accepted in got:
        for h in accepted:
            assert codec.unpack(bytes.fromhex(h)).msg.dir == "host_to_device"
