"""Inspire RH56 driver over RS-485 (pyserial): one request/reply transaction at a time.

`RH56` owns the serial port and does one transaction at a time (thread-safe);
the bus scheduler that keeps up with the glove is `glovity.devices.rh56.bus.HandBus`.

Faults: a missing reply, a reply with a bad checksum or a rejected write raise
`RH56Error` subclasses whose message names the port, the hand id and the fix.
"""

from __future__ import annotations

import collections
import logging
import math
import select
import termios
import threading
import time
from dataclasses import dataclass
from collections.abc import Sequence

from glovity.config import bounded, check_fields
from glovity.devices.health import Health
from glovity.devices.rh56 import codec as c
from glovity.devices.usb import FTDI, FTDI_FT232R, UsbId, resolve_port
from glovity.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)

DEVICE = "RH56 hand"
# USB-RS485 adapters the hand is usually wired through.
CH340 = UsbId(0x1A86, 0x7523, "CH340 USB-RS485 adapter")
CP210X = UsbId(0x10C4, 0xEA60, "CP210x USB-RS485 adapter")
RH56_ADAPTERS = [FTDI_FT232R, FTDI, CH340, CP210X]
# What a transport failure looks like from pyserial on Linux (SerialException is an OSError).
TRANSPORT_ERRORS = (OSError, termios.error)


@dataclass
class RH56Config:
    port: str | None = None  # None: the adapter assigned to role rh56 (`glovity ports --assign`), else by VID:PID
    baud: int = 115200  # devices.md 6.2: 115 200 8N1 default
    hand_id: int = bounded(1, 1, 254)  # factory default id 1
    # Per transaction. A stalled hand is noticed after one timeout (its path goes safe then),
    # so the upper bound keeps that within half a second.
    timeout_s: float = bounded(0.05, 0.005, 0.5, "s")
    retries: int = bounded(0, 0, 5)  # extra attempts per transaction before raising
    # Write acknowledge handling (its frame length is UNCONFIRMED, devices.md 6.2):
    write_ack: bool = True  # wait for the ack after each write
    ack_len: int | None = bounded(None, c.FRAME_OVERHEAD, 64, "bytes")  # total ack frame bytes; None: any
    ack_success_byte: int | None = bounded(1, 0, 255)  # first ack payload byte meaning success; None: any ack
    baud_register: int = 1002  # UNCONFIRMED: 1002 in the manual, 1001 in Inspire's demo

    def validate(self) -> None:
        check_fields(self)
        if self.baud not in c.BAUD_CODES.values():
            raise ConfigError(
                f"baud: {self.baud} is not one the RH56 supports ({', '.join(map(str, sorted(c.BAUD_CODES.values())))})"
            )
        if self.baud_register not in (1001, 1002):
            raise ConfigError(f"baud_register: {self.baud_register} must be 1001 or 1002")

    def __post_init__(self) -> None:
        self.validate()


class RH56Error(DeviceError):
    """A transaction with the hand failed; the message names port, hand id and fix."""


class RH56Timeout(RH56Error):
    """No reply that answers the request came in time (silence, or only garbage)."""


class RH56ChecksumError(RH56Error):
    pass


class RH56WriteRejected(RH56Error):
    pass


class RH56PortLost(RH56Error):
    """The serial port itself failed (adapter unplugged, lost power): the port is closed and
    must be reopened; `HandBus` does that by itself."""


class RH56Fault(RH56Error):
    """The hand reports ERROR bits on at least one DOF."""

    def __init__(self, message: str, errors: tuple[int, ...]):
        super().__init__(message)
        self.errors = errors


def _clamp(v: float, lo: int, hi: int) -> int:
    return max(lo, min(hi, int(round(v))))


class RH56:
    """One RH56 hand on an RS-485 port. No I/O until `connect()`.

    `health` (a `glovity.devices.health.Health`) follows the port: OK after connect(), LOST
    when the port fails (the transaction raises `RH56PortLost` and the port is closed),
    CLOSED after close(). `glovity.devices.rh56.bus.HandBus` moves it for the protocol-level
    faults (no answer, ERROR bits) and reopens the same path with `reopen()`.
    """

    def __init__(self, config: RH56Config | None = None):
        self.config = config or RH56Config()
        self._ser = None
        self._port: str | None = self.config.port
        fixed = {c.CMD_WRITE: self.config.ack_len} if self.config.ack_len else None
        self._matcher = c.ReplyMatcher(fixed_len=fixed)
        self._lock = threading.Lock()  # one transaction at a time
        self._stats_lock = threading.Lock()  # counters: written by the I/O threads, read by anyone
        self._counters: collections.Counter = collections.Counter()
        self.last_tx_t_s: float | None = None
        self.health = Health(DEVICE, self.config.port or "")

    # -- lifecycle ------------------------------------------------------------
    @property
    def port(self) -> str:
        return self._port or "<not connected>"

    @property
    def is_connected(self) -> bool:
        return self._ser is not None

    @property
    def counters(self) -> collections.Counter:
        """A copy of the transaction counters (tx/rx frames, timeouts, dropped replies by reason...)."""
        with self._stats_lock:
            return collections.Counter(self._counters)

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._counters[key] += n

    def connect(self) -> None:
        """Open the port exclusively and check the hand answers (reads ERROR)."""
        if self._ser is not None:
            return
        port = resolve_port(
            "rh56",
            self.config.port,
            RH56_ADAPTERS,
            "Inspire RH56 hand (USB-RS485 adapter)",
            hint="the RH56 is wired through a USB-RS485 adapter (A/B to the hand's 485 pair)",
        )
        self._port = port
        self.health.set_port(port)
        self._open()
        try:
            errors = self.probe(self.read_error)  # the hand answers on this id and baud
        except RH56Error:
            self.close()
            raise
        self.health.ok()
        if any(errors):
            log.warning(
                "RH56 id %d on %s reports errors at connect: %s",
                self.config.hand_id,
                port,
                "; ".join(f"{c.DOF_NAMES[i]}: {c.describe_error(e)}" for i, e in enumerate(errors) if e),
            )

    def _open(self) -> None:
        from glovity.devices.ports import open_serial

        # DeviceBusy (another program holds the port, named with its PID) and DeviceNotFound
        # pass through as they are: neither is a wiring or power problem of the hand.
        self._ser = open_serial(
            self._port,
            f"{DEVICE} id {self.config.hand_id}",
            "Check the USB-RS485 adapter is plugged in and that you are in the 'dialout' group",
            baudrate=self.config.baud,
            timeout=0,
            write_timeout=0.5,
        )
        try:
            self._ser.reset_input_buffer()
        except TRANSPORT_ERRORS as exc:
            self._drop_port()
            raise self._lost(exc, "open") from exc

    def reopen(self, mark_ok: bool = True) -> tuple[int, ...]:
        """Open the same path again after the port was lost and probe the hand (returns ERROR).

        Raises DeviceNotFound while the path is gone, DeviceBusy if another program took it,
        RH56Error if the hand does not answer. `mark_ok=False` leaves `health` to the caller
        (HandBus marks it OK only once its setup is written again)."""
        with self._lock:
            self._drop_port()
        self._open()
        try:
            errors = self.probe(self.read_error)
        except RH56Error:
            with self._lock:
                self._drop_port()
            raise
        if mark_ok:
            self.health.ok()
        return errors

    def probe(self, read, attempts: int = 3):
        """`read()` with up to `attempts` tries on a timeout or bad checksum: for the first
        transaction after opening, where one slow or garbled reply must not fail the start.
        A port failure is never retried."""
        for k in range(attempts):
            try:
                return read()
            except (RH56Timeout, RH56ChecksumError):
                if k == attempts - 1:
                    raise
                self._count("probe_retries")
        raise AssertionError("unreachable")  # pragma: no cover

    def _drop_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except TRANSPORT_ERRORS:  # closing a vanished adapter
                pass

    def close(self) -> None:
        with self._lock:  # a transaction in flight on another thread finishes first
            self._drop_port()
        self.health.closed()

    def __enter__(self) -> RH56:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transactions -----------------------------------------------------------
    def where(self) -> str:
        """ "RH56 hand id N on PORT (BAUD bps)": how every message names the hand."""
        return f"RH56 hand id {self.config.hand_id} on {self.port} ({self.config.baud} bps)"

    def _lost(self, exc: BaseException, what: str) -> RH56PortLost:
        msg = (
            f"{self.where()}: the port failed during {what} ({exc}): the USB-RS485 adapter was unplugged "
            f"or lost power. Plug it back in: the hand path reopens {self.port} by itself"
        )
        self._count("port_lost")
        self.health.lost(msg)
        return RH56PortLost(msg)

    def _transact(self, request: bytes, expect: c.Expect, wait_reply: bool = True) -> c.Frame | None:
        attempts = 1 + self.config.retries
        last: RH56Error | None = None
        with self._lock:
            if self._ser is None:
                raise RH56Error(f"{self.where()}: not connected; call connect() first")
            for attempt in range(attempts):
                if attempt:
                    self._count("retries")
                try:
                    return self._once(request, expect, wait_reply)
                except (RH56Timeout, RH56ChecksumError) as exc:
                    last = exc
                except TRANSPORT_ERRORS as exc:
                    self._drop_port()
                    raise self._lost(exc, expect.what) from exc
        assert last is not None
        raise last

    def _once(self, request: bytes, expect: c.Expect, wait_reply: bool) -> c.Frame | None:
        ser = self._ser
        waiting = ser.in_waiting
        if waiting:
            self._count("stale_bytes", len(ser.read(waiting)))
        m = self._matcher
        m.start(expect)
        try:
            ser.write(request)
        except Exception as exc:
            import serial

            if not isinstance(exc, serial.SerialTimeoutException):
                raise
            raise RH56Timeout(
                f"{self.where()}: could not send {expect.what} within 0.5 s: {exc}. Check the "
                f"USB-RS485 adapter is still connected"
            ) from exc
        self.last_tx_t_s = time.monotonic()
        # Bookkeeping after the bytes are out (the latency of a write ends at ser.write).
        bad_before, dropped_before = m.parser.bad_checksums, m.parser.dropped_bytes
        mismatched_before = dict(m.mismatched)
        self._count("tx_frames")
        if not wait_reply:
            return None
        deadline = self.last_tx_t_s + self.config.timeout_s
        fd = ser.fileno()
        frame = None
        while frame is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            r, _, _ = select.select([fd], [], [], remaining)
            if not r:
                continue
            frame = m.feed(ser.read(ser.in_waiting or 1))
        # Bookkeeping of what was dropped on the way, whether or not the reply came.
        bad = m.parser.bad_checksums - bad_before
        junk = m.parser.dropped_bytes - dropped_before
        wrong = {k: v - mismatched_before[k] for k, v in m.mismatched.items() if v != mismatched_before[k]}
        with self._stats_lock:
            if bad:
                self._counters["bad_checksums"] += bad
            if junk:
                self._counters["garbage_bytes"] += junk
            for k, v in wrong.items():
                self._counters[f"dropped_replies_{k}"] += v
        if frame is not None:
            self._count("rx_frames")
            return frame
        if bad:
            raise RH56ChecksumError(
                f"{self.where()}: reply to {expect.what} had a bad checksum ({bad} corrupt frame(s)). "
                f"Check the RS-485 A/B wiring and termination, the cable length and that only one "
                f"device on the bus uses id {self.config.hand_id}"
            )
        self._count("timeouts")
        if junk or wrong:
            raise RH56Timeout(
                f"{self.where()}: no reply to {expect.what} within {self.config.timeout_s * 1000:.0f} ms, "
                f"only {junk} byte(s) of garbage and {sum(wrong.values())} frame(s) that answer something else "
                f"(dropped). Check the baud ({self.config.baud}), the RS-485 A/B wiring and termination, and that "
                f"no other device on the bus answers as id {self.config.hand_id}"
            )
        raise RH56Timeout(
            f"{self.where()}: no reply to {expect.what} within {self.config.timeout_s * 1000:.0f} ms. "
            f"Check the hand's 24 V supply, the RS-485 A/B wiring, that the hand id is "
            f"{self.config.hand_id} and the baud {self.config.baud} (`glovity hand monitor "
            f"--port {self.port}`)"
        )

    def read_register(self, reg: c.Register) -> tuple[int, ...]:
        frame = self._transact(c.build_read_register(self.config.hand_id, reg), c.Expect.read(self.config.hand_id, reg))
        return c.decode_values(reg, frame.payload)

    def write_register(self, reg: c.Register, values: Sequence[int]) -> None:
        request = c.build_write_register(self.config.hand_id, reg, values)
        expect = c.Expect.ack(self.config.hand_id, reg.addr, reg.nbytes, self.config.ack_len, f"write {reg.name}")
        frame = self._transact(request, expect, wait_reply=self.config.write_ack)
        if frame is not None and not c.ack_ok(frame, self.config.ack_success_byte):
            raise RH56WriteRejected(
                f"{self.where()}: the hand rejected write {reg.name} (ack payload "
                f"{frame.payload.hex(' ')}). Check the values are in range; if the hand works "
                f"anyway, your firmware's ack differs: set ack_success_byte to null"
            )

    # -- units ------------------------------------------------------------------
    def set_angles(self, angles: Sequence[float | None]) -> tuple[int, ...]:
        """Command 6 angles 0..1000 (1000 open), clamped (a command is never refused); None, NaN
        or infinity leaves that DOF unchanged."""
        out = self._six(angles, "angles", 0, 1000, clamp=True)
        self.write_register(c.ANGLE_SET, out)
        return out

    def set_speed(self, speeds: Sequence[float | None] | float) -> tuple[int, ...]:
        """Speed per DOF 1..1000 (1000 ~ 800 ms full stroke); None leaves a DOF unchanged.

        A setting, not a stream of commands: a value out of range is refused (ConfigError
        naming the DOF and the range), never clamped into something else."""
        out = self._six(speeds, "speed", 1, 1000)
        self.write_register(c.SPEED_SET, out)
        return out

    def set_force_threshold(self, forces_g: Sequence[float | None] | float) -> tuple[int, ...]:
        """Force threshold per DOF 1..1000 g (motion stops when FORCE_ACT reaches it); None leaves
        a DOF unchanged. Out of range is refused like `set_speed` (a threshold clamped to 0 would
        stop every finger at first touch, and the hand keeps it)."""
        out = self._six(forces_g, "force_threshold_g", 1, 1000, unit="g")
        self.write_register(c.FORCE_SET, out)
        return out

    @staticmethod
    def _six(values, what: str, lo: int, hi: int, clamp: bool = False, unit: str = "") -> tuple[int, ...]:
        if isinstance(values, (int, float)):
            values = [values] * c.N_DOF
        values = list(values)
        if len(values) != c.N_DOF:
            raise ValueError(f"RH56 {what}: need {c.N_DOF} values ({', '.join(c.DOF_NAMES)}), got {len(values)}")
        out = []
        for name, v in zip(c.DOF_NAMES, values):
            if v is None or (clamp and not math.isfinite(v)):
                out.append(c.ANGLE_KEEP)
            elif clamp:
                out.append(_clamp(v, lo, hi))
            elif isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
                u = f" {unit}" if unit else ""
                raise ConfigError(f"RH56 {what}[{name}]: {v!r} is out of range (allowed: {lo}..{hi}{u})")
            else:
                out.append(int(round(v)))
        return tuple(out)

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
            f"{self.where()} reports a fault: {detail}. The hand path holds the last safe "
            f"command. Remove the obstruction or let the hand cool, then clear it "
            f"(`glovity hand monitor --port {self.port} --clear-error`, or restart `glovity hand "
            f"run`); over-temperature clears itself when the motor cools",
            tuple(errors),
        )
