"""Inspire RH56 driver over RS-485 (pyserial): one request/reply transaction at a time.

`RH56` owns the serial port and does one transaction at a time (thread-safe);
the bus scheduler that keeps up with the glove is `glovity.devices.rh56.bus.HandBus`.

Faults: a missing reply, a reply with a bad checksum or a rejected write raise
`RH56Error` subclasses whose message names the port, the hand id and the fix.
"""

from __future__ import annotations

import collections
import logging
import select
import threading
import time
from dataclasses import dataclass
from collections.abc import Sequence

from glovity.devices.rh56 import codec as c
from glovity.devices.usb import FTDI, FTDI_FT232R, UsbId, find_port
from glovity.errors import ConfigError, DeviceError, DeviceNotFound

log = logging.getLogger(__name__)

# USB-RS485 adapters the hand is usually wired through.
CH340 = UsbId(0x1A86, 0x7523, "CH340 USB-RS485 adapter")
CP210X = UsbId(0x10C4, 0xEA60, "CP210x USB-RS485 adapter")
RH56_ADAPTERS = [FTDI_FT232R, FTDI, CH340, CP210X]


@dataclass
class RH56Config:
    port: str | None = None  # None: find the USB-RS485 adapter by VID:PID
    baud: int = 115200  # devices.md 6.2: 115 200 8N1 default
    hand_id: int = 1  # factory default id
    timeout_s: float = 0.05  # per transaction
    retries: int = 0  # extra attempts per transaction before raising
    # Write acknowledge handling (its frame length is UNCONFIRMED, devices.md 6.2):
    write_ack: bool = True  # wait for the ack after each write
    ack_len: int | None = None  # total ack frame bytes; None: trust the frame's length byte
    ack_success_byte: int | None = 1  # first ack payload byte meaning success; None: any ack
    baud_register: int = 1002  # UNCONFIRMED: 1002 in the manual, 1001 in Inspire's demo

    def validate(self) -> None:
        if self.baud not in c.BAUD_CODES.values():
            raise ConfigError(
                f"baud: {self.baud} is not one the RH56 supports ({', '.join(map(str, sorted(c.BAUD_CODES.values())))})"
            )
        if not 1 <= self.hand_id <= 254:
            raise ConfigError(f"hand_id: {self.hand_id} out of 1..254")
        if not 0.001 <= self.timeout_s <= 5.0:
            raise ConfigError(f"timeout_s: {self.timeout_s} out of 0.001..5")
        if self.retries < 0:
            raise ConfigError("retries: must be >= 0")
        if self.ack_len is not None and not c.FRAME_OVERHEAD <= self.ack_len <= 64:
            raise ConfigError(f"ack_len: {self.ack_len} out of {c.FRAME_OVERHEAD}..64")
        if self.baud_register not in (1001, 1002):
            raise ConfigError(f"baud_register: {self.baud_register} must be 1001 or 1002")

    def __post_init__(self) -> None:
        self.validate()


class RH56Error(DeviceError):
    """A transaction with the hand failed; the message names port, hand id and fix."""


class RH56Timeout(RH56Error):
    pass


class RH56ChecksumError(RH56Error):
    pass


class RH56WriteRejected(RH56Error):
    pass


class RH56Fault(RH56Error):
    """The hand reports ERROR bits on at least one DOF."""

    def __init__(self, message: str, errors: tuple[int, ...]):
        super().__init__(message)
        self.errors = errors


def _clamp(v: float, lo: int, hi: int) -> int:
    return max(lo, min(hi, int(round(v))))


class RH56:
    """One RH56 hand on an RS-485 port. No I/O until `connect()`."""

    def __init__(self, config: RH56Config | None = None):
        self.config = config or RH56Config()
        self._ser = None
        self._port: str | None = self.config.port
        fixed = {c.CMD_WRITE: self.config.ack_len} if self.config.ack_len else None
        self._parser = c.FrameParser(c.REPLY_HEADER, fixed_len=fixed)
        self._lock = threading.Lock()
        self.last_tx_t_s: float | None = None
        self.counters = collections.Counter()

    # -- lifecycle ------------------------------------------------------------
    @property
    def port(self) -> str:
        return self._port or "<not connected>"

    @property
    def is_connected(self) -> bool:
        return self._ser is not None

    def connect(self) -> None:
        if self._ser is not None:
            return
        import serial

        port = self.config.port or find_port(
            RH56_ADAPTERS,
            "Inspire RH56 hand (USB-RS485 adapter)",
            hint="the RH56 is wired through a USB-RS485 adapter (A/B to the hand's 485 pair)",
        )
        self._port = port
        try:
            self._ser = serial.Serial(port, self.config.baud, timeout=0, write_timeout=0.5)
        except (serial.SerialException, OSError) as exc:
            raise DeviceNotFound(
                f"cannot open RH56 port {port}: {exc}. Check the adapter is plugged in, that no "
                f"other program holds the port and that you are in the 'dialout' group"
            ) from exc
        try:
            self._ser.reset_input_buffer()
            errors = self.read_error()  # probe: the hand answers on this id and baud
        except RH56Error:
            self.close()
            raise
        if any(errors):
            log.warning(
                "RH56 id %d on %s reports errors at connect: %s",
                self.config.hand_id,
                port,
                "; ".join(f"{c.DOF_NAMES[i]}: {c.describe_error(e)}" for i, e in enumerate(errors) if e),
            )

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except OSError:  # pragma: no cover - closing a vanished adapter
                pass

    def __enter__(self) -> RH56:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transactions -----------------------------------------------------------
    def _where(self) -> str:
        return f"RH56 hand id {self.config.hand_id} on {self.port} ({self.config.baud} bps)"

    def _transact(self, request: bytes, cmd: int, addr: int, what: str, wait_reply: bool = True) -> c.Frame | None:
        if self._ser is None:
            raise RH56Error(f"{self._where()}: not connected; call connect() first")
        attempts = 1 + self.config.retries
        last: RH56Error | None = None
        with self._lock:
            for _ in range(attempts):
                try:
                    return self._once(request, cmd, addr, what, wait_reply)
                except (RH56Timeout, RH56ChecksumError) as exc:
                    last = exc
                    self.counters["retries"] += 1
        assert last is not None
        raise last

    def _once(self, request: bytes, cmd: int, addr: int, what: str, wait_reply: bool) -> c.Frame | None:
        ser = self._ser
        if ser.in_waiting:
            stale = ser.read(ser.in_waiting)
            self.counters["stale_bytes"] += len(stale)
        self._parser.reset()
        bad_before = self._parser.bad_checksums
        try:
            ser.write(request)
        except Exception as exc:  # serial.SerialTimeoutException, OSError
            raise RH56Timeout(
                f"{self._where()}: could not send {what}: {exc}. Check the USB-RS485 adapter is still connected"
            ) from exc
        self.last_tx_t_s = time.monotonic()
        self.counters["tx_frames"] += 1
        if not wait_reply:
            return None
        deadline = self.last_tx_t_s + self.config.timeout_s
        fd = ser.fileno()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            r, _, _ = select.select([fd], [], [], remaining)
            if not r:
                continue
            chunk = ser.read(ser.in_waiting or 1)
            for frame in self._parser.feed(chunk):
                if frame.hand_id == self.config.hand_id and frame.cmd == cmd and frame.addr == addr:
                    self.counters["rx_frames"] += 1
                    return frame
                self.counters["unexpected_frames"] += 1
        bad = self._parser.bad_checksums - bad_before
        if bad:
            self.counters["bad_checksums"] += bad
            raise RH56ChecksumError(
                f"{self._where()}: reply to {what} had a bad checksum ({bad} corrupt frame(s)). "
                f"Check the RS-485 A/B wiring and termination, the cable length and that only one "
                f"device on the bus uses id {self.config.hand_id}"
            )
        self.counters["timeouts"] += 1
        raise RH56Timeout(
            f"{self._where()}: no reply to {what} within {self.config.timeout_s * 1000:.0f} ms. "
            f"Check the hand's 24 V supply, the RS-485 A/B wiring, that the hand id is "
            f"{self.config.hand_id} and the baud {self.config.baud} (`glovity hand monitor "
            f"--port {self.port}`)"
        )

    def read_register(self, reg: c.Register) -> tuple[int, ...]:
        frame = self._transact(
            c.build_read_register(self.config.hand_id, reg), c.CMD_READ, reg.addr, f"read {reg.name}"
        )
        if len(frame.payload) != reg.nbytes:
            raise RH56Error(
                f"{self._where()}: reply to read {reg.name} carried "
                f"{len(frame.payload)} bytes, expected {reg.nbytes}; is this an RH56 "
                f"with the serial (not Modbus) protocol?"
            )
        return c.decode_values(reg, frame.payload)

    def write_register(self, reg: c.Register, values: Sequence[int]) -> None:
        request = c.build_write_register(self.config.hand_id, reg, values)
        frame = self._transact(request, c.CMD_WRITE, reg.addr, f"write {reg.name}", wait_reply=self.config.write_ack)
        if frame is not None and not c.ack_ok(frame, self.config.ack_success_byte):
            raise RH56WriteRejected(
                f"{self._where()}: the hand rejected write {reg.name} (ack payload "
                f"{frame.payload.hex(' ')}). Check the values are in range; if the hand works "
                f"anyway, your firmware's ack differs: set ack_success_byte to null"
            )

    # -- units ------------------------------------------------------------------
    def set_angles(self, angles: Sequence[float | None]) -> tuple[int, ...]:
        """Command 6 angles 0..1000 (1000 open), clamped; None leaves a DOF unchanged."""
        out = self._six(angles, "angles", 0, 1000)
        self.write_register(c.ANGLE_SET, out)
        return out

    def set_speed(self, speeds: Sequence[float | None] | float) -> tuple[int, ...]:
        """Speed per DOF 0..1000 (1000 ~ 800 ms full stroke), clamped."""
        out = self._six(speeds, "speeds", 0, 1000)
        self.write_register(c.SPEED_SET, out)
        return out

    def set_force_threshold(self, forces_g: Sequence[float | None] | float) -> tuple[int, ...]:
        """Force threshold per DOF 0..1000 g, clamped: motion stops when FORCE_ACT reaches it."""
        out = self._six(forces_g, "force thresholds", 0, 1000)
        self.write_register(c.FORCE_SET, out)
        return out

    @staticmethod
    def _six(values, what: str, lo: int, hi: int) -> tuple[int, ...]:
        if isinstance(values, (int, float)):
            values = [values] * c.N_DOF
        values = list(values)
        if len(values) != c.N_DOF:
            raise ValueError(f"RH56 {what}: need {c.N_DOF} values ({', '.join(c.DOF_NAMES)}), got {len(values)}")
        return tuple(c.ANGLE_KEEP if v is None else _clamp(v, lo, hi) for v in values)

    def read_angles(self) -> tuple[int, ...]:
        return self.read_register(c.ANGLE_ACT)

    def read_forces(self) -> tuple[int, ...]:
        """FORCE_ACT per DOF in grams, signed int16."""
        return self.read_register(c.FORCE_ACT)

    def read_error(self) -> tuple[int, ...]:
        return self.read_register(c.ERROR)

    def read_status(self) -> tuple[int, ...]:
        return self.read_register(c.STATUS)

    def read_temp(self) -> tuple[int, ...]:
        """Temperature per DOF in degrees C."""
        return self.read_register(c.TEMP)

    def clear_error(self) -> None:
        self.write_register(c.CLEAR_ERROR, [1])

    def read_baud_code(self) -> int:
        return self.read_register(c.baud_register(self.config.baud_register))[0]

    def fault_error(self, errors: Sequence[int]) -> RH56Fault:
        detail = "; ".join(f"{c.DOF_NAMES[i]}: {c.describe_error(e)}" for i, e in enumerate(errors) if e)
        return RH56Fault(
            f"{self._where()} reports a fault: {detail}. The hand path holds the last safe "
            f"command. Remove the obstruction or let the hand cool, then clear it "
            f"(`glovity hand monitor --port {self.port} --clear-error`, or restart `glovity hand "
            f"run`); over-temperature clears itself when the motor cools",
            tuple(errors),
        )
