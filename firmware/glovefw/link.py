# The glove's end of the wire protocol (protocol/glove_protocol.json).
#
# Device -> host: 0x00, COBS(frame), 0x00. The leading 0x00 ends any REPL
# text (banner, traceback) printed before the frame, so the host loses no
# frame to it.
# Host -> device: 0x00, COBS(frame) with 0x03 and ESC escaped, 0x00 (the
# leading 0x00 since protocol 1.1: it ends line noise received since the last
# delimiter; a frame without it is still accepted, see protocol/README.md). Because no
# valid host frame contains 0x03, MicroPython's Ctrl-C handling stays on:
# mpremote can always interrupt a streaming glove, and no command can
# interrupt it by accident.
#
# Everything on the steady-state path (send_state, poll, the haptics command)
# works in preallocated buffers with small ints only, so it allocates nothing
# (tests/firmware/mp/test_link.py proves it under micropython.heap_lock()).
from array import array

from glovefw import wire

try:
    from micropython import const
except ImportError:

    def const(x):
        return x


_MAX = const(240)  # wire.MAX_FRAME
_ENC_MAX = const(244)  # MAX + MAX // 254 + 1 code bytes + 2 delimiters
_ESC = const(27)
_ESC_XOR = const(32)


def _make_table():
    t = array("H", [0] * 256)
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
            c &= 0xFFFF
        t[i] = c
    return t


CRC_TABLE = _make_table()


def crc16(buf, n, crc=0xFFFF):
    """CRC-16/CCITT-FALSE of buf[0:n]."""
    t = CRC_TABLE
    for i in range(n):
        crc = ((crc << 8) & 0xFFFF) ^ t[((crc >> 8) ^ buf[i]) & 0xFF]
    return crc


def cobs_encode(src, n, dst, start):
    """COBS-encode src[0:n] into dst from index start; returns the end index."""
    code_at = start
    out = start + 1
    code = 1
    for i in range(n):
        b = src[i]
        if b == 0:
            dst[code_at] = code
            code_at = out
            out += 1
            code = 1
        else:
            dst[out] = b
            out += 1
            code += 1
            if code == 0xFF:
                dst[code_at] = code
                code_at = out
                out += 1
                code = 1
    dst[code_at] = code
    return out


def cobs_decode(buf, n):
    """Decode COBS in place: buf[0:n] -> buf[0:m]; returns m, or -1 if malformed.

    Any 0x00 in the input is malformed (COBS output never contains one), as the
    host's decoder says: an escaped 0x00 (ESC 0x20) cannot smuggle one in.
    """
    r = 0
    w = 0
    while r < n:
        code = buf[r]
        if code == 0:
            return -1
        r += 1
        end = r + code - 1
        if end > n:
            return -1
        while r < end:
            b = buf[r]
            if b == 0:
                return -1
            buf[w] = b
            w += 1
            r += 1
        if code != 0xFF and r < n:
            buf[w] = 0
            w += 1
    return w


class Link:
    def __init__(self, tx, rx):
        self._tx = tx
        self._rx = rx
        self._frame = bytearray(_MAX)
        self._enc = bytearray(_ENC_MAX)
        self._enc_mv = memoryview(self._enc)
        # Fixed-size STATE frames always encode to the same length, so the
        # write can use one memoryview made once (a slice per frame allocates).
        self._state_mv = self._enc_mv[0 : wire.STATE_LEN + 3]
        self._seq = 0
        self._rxbuf = bytearray(_MAX + 8)
        self._rxn = 0
        self._rx_esc = False
        self._rx_overflow = False
        self.cmd = bytearray(_MAX)
        self.cmd_len = 0
        self.cmd_type = 0
        self.cmd_seq = 0
        self.rx_frames = 0
        self.rx_bad = 0
        self.tx_frames = 0
        self.tx_errors = 0

    # -- device -> host -------------------------------------------------
    def _finish(self, n, mv):
        f = self._frame
        c = crc16(f, n)
        f[n] = c & 0xFF
        f[n + 1] = c >> 8
        e = self._enc
        e[0] = 0
        end = cobs_encode(f, n + 2, e, 1)
        e[end] = 0
        self._seq = (self._seq + 1) & 0xFFFF
        if mv is None:
            mv = self._enc_mv[0 : end + 1]
        try:
            self._tx.write(mv)
            self.tx_frames += 1
        except OSError:
            # A host that stopped reading must not stop the glove.
            self.tx_errors += 1

    def send_state(
        self,
        t_us,
        loop_us,
        overruns,
        imu_ok,
        flags,
        b_index,
        b_middle,
        b_ring,
        b_little,
        thumb_bend,
        thumb_rot,
        pinch,
        hall_uv,
        e_thumb,
        e_index,
        e_middle,
        e_ring,
        e_little,
        thumb_rot_drift,
    ):
        n = wire.pack_state(
            self._frame,
            self._seq,
            t_us,
            loop_us,
            overruns,
            imu_ok,
            flags,
            b_index,
            b_middle,
            b_ring,
            b_little,
            thumb_bend,
            thumb_rot,
            pinch,
            hall_uv,
            e_thumb,
            e_index,
            e_middle,
            e_ring,
            e_little,
            thumb_rot_drift,
        )
        self._finish(n, self._state_mv)

    def send_status(self, reason, imu_present, imu_sane, hall_ok, hall_uv, erm_ok, loop_hz, restarts, free_heap):
        n = wire.pack_status(
            self._frame,
            self._seq,
            reason,
            imu_present,
            imu_sane,
            hall_ok,
            hall_uv,
            erm_ok,
            loop_hz,
            restarts,
            free_heap,
        )
        self._finish(n, None)

    def send_log(self, level, text):
        n = wire.pack_log(self._frame, self._seq, level, _utf8(text))
        self._finish(n, None)

    def send_version(self, token, glove_id, fw=(0, 1, 0)):
        n = wire.pack_version(
            self._frame, self._seq, token, wire.PROTO_MAJOR, wire.PROTO_MINOR, fw[0], fw[1], fw[2], _utf8(glove_id)
        )
        self._finish(n, None)

    def send_ack(self, cmd_type, cmd_seq, result, value=0):
        n = wire.pack_ack(self._frame, self._seq, cmd_type, cmd_seq, result, value)
        self._finish(n, None)

    def send_config_value(self, cmd_seq, result, text):
        n = wire.pack_config_value(self._frame, self._seq, cmd_seq, result, _utf8(text))
        self._finish(n, None)

    # -- host -> device -------------------------------------------------
    def poll(self, max_bytes=64):
        """Read waiting bytes; return the type of one complete valid command, or 0."""
        rx = self._rx
        buf = self._rxbuf
        for _ in range(max_bytes):
            b = rx.read_byte()
            if b < 0:
                return 0
            if b == 0:
                n = self._rxn
                self._rxn = 0
                self._rx_esc = False
                if self._rx_overflow:
                    self._rx_overflow = False
                    self.rx_bad += 1
                    continue
                if n == 0:
                    continue
                t = self._accept(n)
                if t:
                    return t
                continue
            if b == _ESC:
                self._rx_esc = True
                continue
            if self._rx_esc:
                b ^= _ESC_XOR
                self._rx_esc = False
            if self._rxn < _MAX + 8:
                buf[self._rxn] = b
                self._rxn += 1
            else:
                self._rx_overflow = True
        return 0

    def _accept(self, n):
        buf = self._rxbuf
        m = cobs_decode(buf, n)
        if m < wire.HEADER_LEN + wire.CRC_LEN:
            self.rx_bad += 1
            return 0
        c = crc16(buf, m - 2)
        if buf[m - 2] != (c & 0xFF) or buf[m - 1] != (c >> 8) or buf[0] != wire.PROTO_MAJOR:
            self.rx_bad += 1
            return 0
        t = buf[1]
        ok = False
        for row in wire.H2D_LENGTHS:
            if row[0] == t:
                ok = row[1] <= m <= row[2]
                break
        if not ok:
            self.rx_bad += 1
            return 0
        cmd = self.cmd
        for i in range(m):
            cmd[i] = buf[i]
        self.cmd_len = m
        self.cmd_type = t
        self.cmd_seq = buf[2] | (buf[3] << 8)
        self.rx_frames += 1
        return t

    def cmd_u8(self, offset):
        """Byte `offset` of the last command's body."""
        return self.cmd[wire.HEADER_LEN + offset]

    def cmd_u16(self, offset):
        i = wire.HEADER_LEN + offset
        return self.cmd[i] | (self.cmd[i + 1] << 8)

    def cmd_text(self, offset=0):
        """Trailing text of the last command (allocates: config commands only)."""
        start = wire.HEADER_LEN + offset
        return bytes(self.cmd[start : self.cmd_len - wire.CRC_LEN]).decode()


class StdioRx:
    """Non-blocking byte reader on the USB REPL's stdin: select.poll + one byte per call.

    poll only promises that one byte is ready, and stdin.readinto blocks
    until its whole buffer is filled, so read exactly one byte at a time.
    """

    def __init__(self):
        import select
        import sys

        self._poll = select.poll()
        self._poll.register(sys.stdin, select.POLLIN)
        self._b = bytearray(1)
        self._mv = memoryview(self._b)
        self._stdin = sys.stdin.buffer

    def read_byte(self):
        for _ in self._poll.ipoll(0):
            if self._stdin.readinto(self._mv):
                return self._b[0]
            return -1
        return -1


def stdio_link():
    """The Link on the board: frames out on stdout, commands in on stdin."""
    import sys

    return Link(sys.stdout.buffer, StdioRx())


def _utf8(text):
    if isinstance(text, str):
        return text.encode()
    return text
