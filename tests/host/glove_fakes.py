"""A minimal glove for GloveLink tests, built on the FIRMWARE's own link code.

It is not the glove twin (that runs the whole firmware on emulated sensors):
it streams STATE frames with a ramp through `glovefw.link.Link` on a pty and
answers PING and HAPTICS like the firmware, with knobs for faults the link
must survive (REPL text, corrupted bytes, a foreign protocol major, a stall).
"""

from __future__ import annotations

import threading

from glovefw import link as fw_link
from glovefw import wire

from glovity.devices.twinport import Twin


class _PortTx:
    def __init__(self, twin):
        self.twin = twin

    def write(self, mv):
        data = bytes(mv)
        if self.twin.corrupt_next:
            self.twin.corrupt_next -= 1
            b = bytearray(data)
            b[len(b) // 2] ^= 0x10
            data = bytes(b)
        if self.twin.major_override is not None:
            # Re-encode with another protocol major (a glove with other firmware).
            from cobs import cobs
            from glovity.protocol import codec

            frame = bytearray(cobs.decode(data.strip(b"\x00")))
            frame[0] = self.twin.major_override
            frame[-2:] = codec.crc16(bytes(frame[:-2])).to_bytes(2, "little")
            data = codec.frame_device(bytes(frame))
        if self.twin.collect is not None:
            self.twin.collect += data
        else:
            self.twin.send(data)
        return len(mv)


class _Rx:
    def __init__(self):
        self.buf = bytearray()
        self.lock = threading.Lock()

    def push(self, data):
        with self.lock:
            self.buf += data

    def read_byte(self):
        with self.lock:
            if not self.buf:
                return -1
            b = self.buf[0]
            del self.buf[0]
            return b


class FirmwareLinkGlove(Twin):
    device = "glove"

    def __init__(self, rate_hz: float = 200.0, glove_id: str = "test-glove-01"):
        super().__init__()
        self.tick_period_s = 1.0 / rate_hz
        self.glove_id = glove_id
        self.rx = _Rx()
        self.link = fw_link.Link(_PortTx(self), self.rx)
        self.t_us = 0
        self.wrap_offset_us = 0
        self.n = 0
        self.haptics: list[tuple[int, ...]] = []
        self.corrupt_next = 0
        self.major_override: int | None = None
        self.stalled = False
        self.answer_ping = True
        self.text_before_next: bytes = b""
        self.burst = 1  # STATE frames per tick, in one write (a host reader that was late reads them at once)
        self.collect: bytearray | None = None

    def on_rx(self, data, now_s):
        self.rx.push(data)
        lk = self.link
        while True:
            t = lk.poll()
            if not t:
                break
            if t == wire.MSG_PING and self.answer_ping:
                lk.send_version(lk.cmd_u16(0), self.glove_id)
            elif t == wire.MSG_HAPTICS:
                self.haptics.append(tuple(lk.cmd_u8(i) for i in range(5)))

    def tick(self, now_s):
        if self.stalled:
            return
        if self.text_before_next:
            self.send(self.text_before_next)
            self.text_before_next = b""
        burst = self.burst
        if burst > 1:
            self.collect = bytearray()
        for _ in range(burst):
            self.n += 1
            t = (self.wrap_offset_us + int(self.n * self.tick_period_s * 1e6)) % (1 << 30)
            self.t_us = t
            bend = (self.n * 10) % 9000
            self.link.send_state(t, 500, 0, 63, 0, bend, bend, bend, bend, 100, -100, 5000, 1650000, 0, 0, 0, 0, 0, 150)
        if self.collect is not None:
            data, self.collect = bytes(self.collect), None
            self.send(data)
