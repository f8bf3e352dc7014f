"""FT300 twin: Modbus registers and the 100 Hz stream on a pseudo-terminal.

Behaves as the start-up sequence of the ROS driver expects (facts sheet,
FT300 section 5.4): FC03 reads of registers 180..185, 190..192, 410,
500..502, 510..514; FC16 write of 0x0200 to 410 answered with the 8-byte
echo, then streaming; while streaming it does not answer Modbus and stops
when it receives a jam of 0xFF bytes.

The reported wrench is wrench_fn(t) (t: seconds since the twin's first
reading; an arm twin can ignore it and return its current contact wrench; it
runs on the twin thread, so keep it quick) + a simulated payload (bias, mass and
centre of mass under the gravity direction set with set_gravity_in_sensor)
+ Gaussian noise, clipped to the int16 range like the real encoding.

Fault injection: inject_drop_bytes, inject_bad_crc, stall / resume,
set_saturation, and the shared unplug / replug (a replug is a power cycle: the
sensor comes back in Modbus mode, not streaming) / inject_garbage.

Constructor parameters are checked (ConfigError naming the parameter, as
`glovity twin ft300` reports them). A wrench_fn that returns a non-finite value
sends no frame for that tick (counted in `invalid_wrenches`, logged once): a
real sensor cannot encode NaN, and the twin must not die of it.
"""

from __future__ import annotations

import math

import logging
import struct
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from glovity.devices.ft300 import codec
from glovity.devices.twinport import Twin
from glovity.errors import ConfigError

log = logging.getLogger(__name__)

STANDARD_GRAVITY_MPS2 = 9.80665


def _vector(name: str, value, n: int, limit: float) -> None:
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ConfigError(f"twin ft300: {name} must be {n} numbers, got {value!r}") from None
    if len(vals) != n:
        raise ConfigError(f"twin ft300: {name} must be {n} numbers, got {len(vals)}")
    for i, v in enumerate(vals):
        if not math.isfinite(v) or abs(v) > limit:
            raise ConfigError(f"twin ft300: {name}[{i}] = {v!r} must be a finite number within +-{limit:g}")


def _number(name: str, value, lo: float, hi: float, unit: str = "") -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise ConfigError(
            f"twin ft300: {name} {value!r} is out of range (allowed: {lo:g}..{hi:g}{' ' + unit if unit else ''})"
        )


def _check_twin_args(
    wrench_fn, wrench, serial, firmware, year, slave_id, bias, mass, com, gravity, nf, nt, jam, rf, rt
) -> None:
    if wrench is not None and wrench_fn is not None:
        raise ConfigError("twin ft300: give wrench or wrench_fn, not both")
    if wrench is not None:
        _vector("wrench", wrench, 6, 1e4)
    try:
        codec.encode_serial(serial)
    except (ValueError, TypeError, AttributeError, UnicodeEncodeError):
        raise ConfigError(
            f"twin ft300: serial {serial!r} must look like ABC-1234 (three ASCII characters, '-', a number)"
        ) from None
    try:
        codec.encode_firmware(firmware)
    except (ValueError, TypeError, AttributeError, UnicodeEncodeError):
        raise ConfigError(f"twin ft300: firmware {firmware!r} must look like FTS-3.0.1") from None
    if isinstance(year, bool) or not isinstance(year, int) or not 0 <= year <= 0xFFFF:
        raise ConfigError(f"twin ft300: production_year {year!r} is out of range (allowed: 0..65535)")
    if isinstance(slave_id, bool) or not isinstance(slave_id, int) or not 1 <= slave_id <= 247:
        raise ConfigError(f"twin ft300: slave_id {slave_id!r} is out of range (allowed: 1..247)")
    _vector("bias", bias, 6, 1e4)
    _number("payload_mass_kg", mass, 0.0, 100.0, "kg")
    _vector("payload_com_m", com, 3, 10.0)
    _vector("gravity_in_sensor", gravity, 3, 100.0)
    _number("noise_force_n", nf, 0.0, 100.0, "N")
    _number("noise_torque_nm", nt, 0.0, 10.0, "N*m")
    if isinstance(jam, bool) or not isinstance(jam, int) or not 1 <= jam <= 10_000:
        raise ConfigError(f"twin ft300: jam_min_bytes {jam!r} is out of range (allowed: 1..10000)")
    _number("range_force_n", rf, 1.0, 10_000.0, "N")
    _number("range_torque_nm", rt, 0.1, 1_000.0, "N*m")


class FT300Twin(Twin):
    device = "ft300"
    tick_period_s = 0.01  # 100 Hz stream

    def __init__(
        self,
        wrench_fn: Callable[[float], Sequence[float]] | None = None,
        wrench: Sequence[float] | None = None,  # a constant contact wrench (instead of wrench_fn)
        serial: str = "TWN-0001",
        firmware: str = "FTS-3.0.1",
        production_year: int = 2026,
        slave_id: int = codec.SLAVE_ID,
        bias: Sequence[float] = (0.0,) * 6,
        payload_mass_kg: float = 0.0,
        payload_com_m: Sequence[float] = (0.0, 0.0, 0.0),
        gravity_in_sensor: Sequence[float] = (0.0, 0.0, STANDARD_GRAVITY_MPS2),  # tool hanging down
        noise_force_n: float = 0.0,
        noise_torque_nm: float = 0.0,
        seed: int = 0,
        jam_min_bytes: int = 10,
        streaming: bool = False,
        range_force_n: float = 300.0,
        range_torque_nm: float = 30.0,
    ) -> None:
        super().__init__()
        _check_twin_args(
            wrench_fn,
            wrench,
            serial,
            firmware,
            production_year,
            slave_id,
            bias,
            payload_mass_kg,
            payload_com_m,
            gravity_in_sensor,
            noise_force_n,
            noise_torque_nm,
            jam_min_bytes,
            range_force_n,
            range_torque_nm,
        )
        if wrench is not None:
            const = [float(v) for v in wrench]
            wrench_fn = lambda t: const  # noqa: E731
        self.wrench_fn = wrench_fn
        self.invalid_wrenches = 0
        self.serial_number = serial
        self.firmware = firmware
        self.slave_id = slave_id
        self.jam_min_bytes = jam_min_bytes
        self.range_force_n = range_force_n
        self.range_torque_nm = range_torque_nm
        self.bias = np.asarray(bias, dtype=float).reshape(6)
        self.payload_mass_kg = float(payload_mass_kg)
        self.payload_com_m = np.asarray(payload_com_m, dtype=float).reshape(3)
        self.noise_force_n = noise_force_n
        self.noise_torque_nm = noise_torque_nm
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._gravity = np.asarray(gravity_in_sensor, dtype=float).reshape(3)
        self._regs: dict[int, int] = {}
        for i, v in enumerate(codec.encode_firmware(firmware)):
            self._regs[codec.REG_FIRMWARE + i] = v
        for i, v in enumerate(codec.encode_serial(serial)):
            self._regs[codec.REG_SERIAL + i] = v
        self._regs[codec.REG_PRODUCTION_YEAR] = production_year
        self._regs[codec.REG_STREAM_SELECT] = 0
        for a in range(codec.REG_FORCE_X, codec.REG_FORCE_X + 6):
            self._regs[a] = 0
        for a in range(codec.REG_ACCEL_X, codec.REG_ACCEL_X + 3):
            self._regs[a] = 0
        self.streaming = streaming  # a sensor may already stream at power-up
        self._rx = bytearray()
        self._jam_run = 0
        self._t0: float | None = None
        # faults
        self._drop_pending = 0
        self._drop_offset = 0
        self._bad_crc_pending = 0
        self._bad_crc_poison: Sequence[float] | None = None
        self._stall_until: float | None = None
        self._stall_forever = False
        self._stall_until_restart = False
        self._saturate = False
        # counters (read by tests)
        self.frames_sent = 0
        self.bad_frames_sent = 0
        self.bytes_dropped = 0
        self.jams_received = 0
        self.stream_starts = 0
        self.requests_ignored_while_streaming = 0
        self.modbus_requests = 0
        self.sent_wrenches: list[tuple[float, ...]] = []  # values of the good frames, as encoded
        self.poison_wrenches: list[tuple[float, ...]] = []  # values carried by corrupted frames

    def settings(self) -> dict:
        return {
            "baud": 19200,
            "bytesize": 8,
            "parity": "N",
            "stopbits": 1,
            "slave_id": self.slave_id,
            "serial": self.serial_number,
            "firmware": self.firmware,
            "rate_hz": round(1.0 / self.tick_period_s),
        }

    # -- physics ------------------------------------------------------------
    def set_gravity_in_sensor(self, g: Sequence[float]) -> None:
        """Gravity (m/s^2) in the sensor frame: where the arm holds the wrist now."""
        with self._lock:
            self._gravity = np.asarray(g, dtype=float).reshape(3)

    def true_wrench(self, t_s: float) -> np.ndarray:
        """What the sensor measures before noise and int16 encoding."""
        w = np.zeros(6) if self.wrench_fn is None else np.asarray(self.wrench_fn(t_s), dtype=float).reshape(6)
        with self._lock:
            g = self._gravity.copy()
        f = self.payload_mass_kg * g
        payload = np.concatenate((f, np.cross(self.payload_com_m, f)))
        return w + self.bias + payload

    def _measure(self, t_s: float) -> np.ndarray:
        w = self.true_wrench(t_s)
        if self.noise_force_n or self.noise_torque_nm:
            sd = np.array([self.noise_force_n] * 3 + [self.noise_torque_nm] * 3)
            w = w + self._rng.normal(0.0, 1.0, 6) * sd
        lim = np.array([self.range_force_n] * 3 + [self.range_torque_nm] * 3)
        if self._saturate:
            # an overloaded sensor: every axis pinned at full scale (sign of the true value)
            w = np.where(w < 0, -lim, lim)
        return np.clip(w, -lim, lim)

    # -- fault injection ----------------------------------------------------
    def inject_drop_bytes(self, n: int, offset: int = 5) -> None:
        """Leave out n bytes of the outgoing stream, starting `offset` bytes into the next frame."""
        with self._lock:
            self._drop_pending += n
            self._drop_offset = offset

    def inject_bad_crc(self, n_frames: int, poison: Sequence[float] | None = None) -> None:
        """The next n frames carry `poison` (default: the true value + 50 N / 5 N*m) with the CRC
        of the true value, as if the payload was corrupted on the wire."""
        with self._lock:
            self._bad_crc_pending += n_frames
            self._bad_crc_poison = poison

    def stall(self, duration_s: float | None = None, until_restart: bool = False) -> None:
        """Stop sending frames: for duration_s, until resume(), or (until_restart) until the host
        jams and restarts the stream."""
        with self._lock:
            self._stall_until_restart = until_restart
            self._stall_forever = duration_s is None and not until_restart
            self._stall_until = None if duration_s is None else time.monotonic() + duration_s

    def resume(self) -> None:
        with self._lock:
            self._stall_until = None
            self._stall_forever = False
            self._stall_until_restart = False

    def set_saturation(self, on: bool = True) -> None:
        self._saturate = bool(on)

    @property
    def stalled(self) -> bool:
        with self._lock:
            if self._stall_forever or self._stall_until_restart:
                return True
            return self._stall_until is not None and time.monotonic() < self._stall_until

    def on_replug(self) -> None:
        """Power cycle: Modbus mode (not streaming), no pending faults."""
        with self._lock:
            self.streaming = False
            self._rx.clear()
            self._jam_run = 0
            self._stall_until = None
            self._stall_forever = False
            self._stall_until_restart = False
            self._drop_pending = self._bad_crc_pending = 0

    # -- wire ---------------------------------------------------------------
    def on_rx(self, data: bytes, now_s: float) -> None:
        if self.streaming:
            # Streaming: Modbus is not answered; a run of 0xFF stops the stream.
            for b in data:
                if b == codec.JAM_BYTE:
                    self._jam_run += 1
                    if self._jam_run >= self.jam_min_bytes:
                        self.streaming = False
                        self.jams_received += 1
                        self._rx.clear()
                        log.debug("twin ft300: jam received, stream stopped")
                        break
                else:
                    self._jam_run = 0
            if self.streaming:
                self.requests_ignored_while_streaming += 1
            return
        self._rx += data
        self._parse_requests()

    def _parse_requests(self) -> None:
        buf = self._rx
        while len(buf) >= 2:
            if buf[0] != self.slave_id or buf[1] not in (codec.FC_READ_HOLDING, codec.FC_WRITE_MULTIPLE):
                del buf[:1]  # jam bytes, noise, other slaves
                continue
            if buf[1] == codec.FC_READ_HOLDING:
                need = 8
            else:
                if len(buf) < 7:
                    return
                need = 9 + buf[6]
            if len(buf) < need:
                return
            frame = bytes(buf[:need])
            if not codec.crc_ok(frame):
                del buf[:1]
                continue
            del buf[:need]
            self.modbus_requests += 1
            self._handle(frame)
            if self.streaming:
                buf.clear()
                return

    def _handle(self, frame: bytes) -> None:
        fc = frame[1]
        addr, count = struct.unpack(">HH", frame[2:6])
        if fc == codec.FC_READ_HOLDING:
            if not 1 <= count <= 125:
                self.send(codec.exception_reply(self.slave_id, fc, 3))
                return
            if any(a not in self._regs for a in range(addr, addr + count)):
                self.send(codec.exception_reply(self.slave_id, fc, 2))
                return
            self._refresh_live_registers()
            self.send(codec.read_reply(self.slave_id, [self._regs[a] for a in range(addr, addr + count)]))
            return
        values = list(struct.unpack(f">{count}H", frame[7 : 7 + 2 * count])) if frame[6] == 2 * count else None
        if values is None:
            self.send(codec.exception_reply(self.slave_id, fc, 3))
            return
        if addr != codec.REG_STREAM_SELECT or count != 1:
            self.send(codec.exception_reply(self.slave_id, fc, 2))
            return
        self._regs[addr] = values[0]
        self.send(codec.write_reply(self.slave_id, addr, count))
        if values[0] == codec.STREAM_START_VALUE:
            self.streaming = True
            self.stream_starts += 1
            self._jam_run = 0
            with self._lock:
                if self._stall_until_restart:
                    self._stall_until_restart = False

    def _refresh_live_registers(self) -> None:
        now = time.monotonic()
        w = self._measure(self._t(now))
        counts = codec.wrench_to_counts(np.where(np.isfinite(w), w, 0.0))  # NaN cannot be encoded
        for i, c in enumerate(counts):
            self._regs[codec.REG_FORCE_X + i] = c & 0xFFFF
        with self._lock:
            g = self._gravity.copy()
        acc = -g / STANDARD_GRAVITY_MPS2 * 1000.0  # accelerometer reads the reaction to gravity, in mg
        for i, v in enumerate(acc):
            self._regs[codec.REG_ACCEL_X + i] = int(round(v)) & 0xFFFF

    def _t(self, now: float) -> float:
        if self._t0 is None:
            self._t0 = now
        return now - self._t0

    def tick(self, now_s: float) -> None:
        if not self.streaming or self.stalled:
            return
        w = self._measure(self._t(now_s))
        if not np.all(np.isfinite(w)):
            self.invalid_wrenches += 1
            if self.invalid_wrenches == 1:
                log.warning("twin ft300: wrench_fn returned %s; no frame is sent while it is not finite", list(w))
            return
        frame = codec.encode_stream_frame(w)
        values = codec.counts_to_wrench(codec.wrench_to_counts(w))
        with self._lock:
            bad = self._bad_crc_pending > 0
            if bad:
                self._bad_crc_pending -= 1
                poison = self._bad_crc_poison
            drop = self._drop_pending
            offset = self._drop_offset
        if bad:
            if poison is None:
                poison = [v + (50.0 if i < 3 else 5.0) for i, v in enumerate(values)]
            body = codec.STREAM_HEADER + struct.pack("<6h", *codec.wrench_to_counts(poison))
            frame = body + frame[14:]  # CRC of the true payload: the frame fails its check
            if codec.crc_ok(frame):  # poison equal to the value: still make it fail
                frame = frame[:14] + bytes((frame[14] ^ 0xFF, frame[15]))
            self.poison_wrenches.append(codec.counts_to_wrench(codec.wrench_to_counts(poison)))
            self.bad_frames_sent += 1
        else:
            self.sent_wrenches.append(values)
        if drop:
            k = min(drop, len(frame) - offset) if offset < len(frame) else 0
            if k > 0:
                frame = frame[:offset] + frame[offset + k :]
                with self._lock:
                    self._drop_pending -= k
                    self._drop_offset = 0
                self.bytes_dropped += k
            else:
                with self._lock:
                    self._drop_offset = max(0, offset - len(frame))
        self.send(frame)
        self.frames_sent += 1


def scripted_contact(t_s: float) -> list[float]:
    """A contact that presses along each base mode in turn (2 s each, 8 s cycle): fx, fy, fz, tz."""
    phase = t_s % 8.0
    k = int(phase // 2.0)
    s = math.sin(math.pi * (phase % 2.0) / 2.0) ** 2  # 0 -> 1 -> 0 over 2 s
    w = [0.0] * 6
    if k == 0:
        w[0], w[4] = 8.0 * s, 0.2 * s
    elif k == 1:
        w[1], w[3] = 8.0 * s, -0.2 * s
    elif k == 2:
        w[2] = 10.0 * s
    else:
        w[5] = 0.8 * s
    return w
