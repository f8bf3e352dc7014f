"""Inspire RH56 driver over RS-485 (pyserial) and the bus scheduler that keeps up with the glove.

`RH56` owns the serial port and does one request/reply transaction at a time
(thread-safe). `HandBus` runs the bus on its own thread: every cycle writes
ANGLE_SET (the newest command, or the held one) and then one read from a
rotation in which FORCE_ACT is every other read and ANGLE_ACT / STATUS /
ERROR share the rest. At 115 200 bps a 6-angle write is 1.74 ms + 0.78 ms
ack and a force read 0.78 ms + 1.74 ms (devices.md 6.2 and 13), so a cycle
is about 5 ms on the wire: 200 writes/s and 100 force reads/s at most.

A cycle starts as soon as a new command arrives and at least every
``idle_period_s`` otherwise. When the bus thread is idle, `command()` writes
ANGLE_SET itself, on the caller's (glove reader's) thread, so a frame's bytes
go out without waiting for another thread to be scheduled
(``write_on_caller``; the caller is then busy for the write and its ack,
about 2.5 ms), and the bus thread places the read after it. `FrameClock`
predicts the next glove frame's arrival from the glove's own sample clock
(``device_t_s``) and tracks how early frames come against that prediction:
after a write, the read is started only if it ends ``read_margin_s`` plus
that early-arrival quantile before the predicted arrival, and is deferred
otherwise, but never for longer than ``max_read_gap_s``. At the glove's
default 100 Hz that gives 100 writes/s and 44-50 force reads/s; at 200 Hz,
200 writes/s and 20-25 force reads/s. ``fill_idle_reads`` adds reads between
frames where they fit the same rule (off by default).

Faults: a missing reply, a reply with a bad checksum or a rejected write raise
`RH56Error` subclasses whose message names the port, the hand id and the fix.
ERROR bits make `HandBus` hold the last command it wrote before the fault
(new commands are ignored) until `clear_fault()`.
"""

from __future__ import annotations

import collections
import logging
import select
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Sequence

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


# ---------------------------------------------------------------------------
# Bus scheduler
# ---------------------------------------------------------------------------

READS = {"forces": c.FORCE_ACT, "angles": c.ANGLE_ACT, "status": c.STATUS, "error": c.ERROR}


class FrameClock:
    """Predicts the host arrival of the next glove frame from the glove's own sample clock.

    Pure bookkeeping, no clock reads: fed ``(device_t_s, host_t_s)`` for every
    frame (the glove's unwrapped sampling time and the host's arrival time,
    both in seconds). The glove samples on a fixed grid, so the next frame's
    sampling time is the grid point after the newest one; its arrival is that
    plus the transport offset, taken as the minimum of ``host - device`` over
    the last ``window`` frames (the fastest transport seen, so a late frame
    does not push the prediction late). The grid point is the earliest of
    ``D_j + n * period`` over the last few frames, so one late sample does not
    shift it either. How early each frame came against its prediction is kept,
    and `read_fits` asks a read to end ``margin_s`` plus the ``early_quantile``
    of those before the prediction.
    """

    _GRID_FRAMES = 8  # recent frames the grid point is taken from
    _MAX_GAP_S = 1.0  # a longer silence (or a device clock step back): start over

    def __init__(
        self, window: int = 200, early_quantile: float = 0.99, margin_s: float = 0.0003, early_window: int = 500
    ):
        self.window = window
        self.early_quantile = early_quantile
        self.margin_s = margin_s
        self._offsets: collections.deque = collections.deque(maxlen=window)
        self._deltas: collections.deque = collections.deque(maxlen=64)
        self._recent: collections.deque = collections.deque(maxlen=self._GRID_FRAMES)
        self._early: collections.deque = collections.deque(maxlen=early_window)
        self.period_s: float | None = None
        self.offset_s: float | None = None
        self.early_s = 0.0  # the early_quantile of recent early arrivals
        self._since_quantile = 0
        self.frames = 0

    def reset(self) -> None:
        for d in (self._offsets, self._deltas, self._recent, self._early):
            d.clear()
        self.period_s = self.offset_s = None
        self.early_s = 0.0

    def note_frame(self, device_t_s: float, host_t_s: float) -> None:
        if self._recent:
            dt = device_t_s - self._recent[-1]
            if not 0.0 < dt <= self._MAX_GAP_S:
                self.reset()
            else:
                predicted = self.next_arrival_s()
                if predicted is not None:
                    # predicted was for the frame after the newest; a gap of n periods moves it on
                    n = max(1, round(dt / self.period_s))
                    predicted += (n - 1) * self.period_s
                    self._early.append(max(0.0, predicted - host_t_s))
                    self._since_quantile += 1
                    if self._since_quantile >= 20 or len(self._early) < 20:
                        self._since_quantile = 0
                        srt = sorted(self._early)
                        self.early_s = srt[min(len(srt) - 1, int(self.early_quantile * len(srt)))]
                self._deltas.append(dt)
                srt = sorted(self._deltas)
                self.period_s = srt[len(srt) // 2]
        self._recent.append(device_t_s)
        self._offsets.append(host_t_s - device_t_s)
        self.offset_s = min(self._offsets)
        self.frames += 1

    def next_arrival_s(self) -> float | None:
        """Earliest expected host arrival of the frame after the newest, or None if unknown."""
        if self.period_s is None or self.offset_s is None or not self._recent:
            return None
        p = self.period_s
        last = self._recent[-1]
        grid = min(d + (round((last - d) / p) + 1) * p for d in self._recent)
        return grid + self.offset_s

    def read_fits(self, now_s: float, read_s: float) -> bool:
        """True if a read of `read_s` started at `now_s` ends before the next frame (with margin).

        Unknown timing (fewer than two frames) counts as room; an overdue frame does not.
        """
        nxt = self.next_arrival_s()
        if nxt is None:
            return True
        return now_s + read_s + self.margin_s + self.early_s < nxt


@dataclass
class HandBusConfig:
    # Write at least this often when no new command arrives (keep-alive cycle);
    # longer than a glove period so keep-alive cycles do not delay glove frames.
    idle_period_s: float = 0.025
    # Between glove frames, add reads while they fit before the next predicted frame
    # (more force reads; a frame earlier than the margin allows waits for one in flight).
    fill_idle_reads: bool = False
    # After a write, a read is deferred if it would not end (with the margins below)
    # before the next glove frame, but never for longer than this (so reads keep
    # >= 1 / max_read_gap_s).
    max_read_gap_s: float = 0.02
    # A read after a write must end this long, plus the `early_quantile` of how early
    # recent frames came against the prediction, before the next frame is predicted.
    read_margin_s: float = 0.0003
    early_quantile: float = 0.99
    # Frames the glove clock's offset (min of arrival - device time) is taken over.
    clock_window: int = 200
    # When the bus thread is idle, command() writes ANGLE_SET on the caller's thread (the
    # glove reader) instead of waking the bus thread: no thread wake-up in the latency,
    # but the caller is blocked for the write and its ack (~2.5 ms at 115 200 bps).
    write_on_caller: bool = True
    # One read per cycle, taken in turn: forces every other cycle.
    read_pattern: tuple[str, ...] = ("forces", "angles", "forces", "status", "forces", "error")
    # First command: move from the measured angles to the target over this time.
    ramp_s: float = 1.0
    # Consecutive failed transactions after which the hand counts as lost.
    max_consecutive_failures: int = 5

    def validate(self) -> None:
        if not 0.001 <= self.idle_period_s <= 1.0:
            raise ConfigError(f"idle_period_s: {self.idle_period_s} out of 0.001..1")
        if not 0.0 < self.max_read_gap_s <= 1.0:
            raise ConfigError(f"max_read_gap_s: {self.max_read_gap_s} out of 0..1")
        if not 0.0 <= self.read_margin_s <= 0.05:
            raise ConfigError(f"read_margin_s: {self.read_margin_s} out of 0..0.05")
        if not 0.5 <= self.early_quantile <= 1.0:
            raise ConfigError(f"early_quantile: {self.early_quantile} out of 0.5..1")
        if not 8 <= self.clock_window <= 10_000:
            raise ConfigError(f"clock_window: {self.clock_window} out of 8..10000")
        if not self.read_pattern:
            raise ConfigError("read_pattern: must not be empty")
        for r in self.read_pattern:
            if r not in READS:
                raise ConfigError(f"read_pattern: {r!r} is not one of {', '.join(READS)}")
        if self.ramp_s < 0:
            raise ConfigError("ramp_s: must be >= 0")
        if self.max_consecutive_failures < 1:
            raise ConfigError("max_consecutive_failures: must be >= 1")


@dataclass(frozen=True)
class HandFeedback:
    angles: tuple[int, ...] | None
    forces_g: tuple[int, ...] | None
    status: tuple[int, ...] | None
    error: tuple[int, ...] | None
    t_forces_s: float | None  # time.monotonic() of the last good force read
    t_ok_s: float | None  # last successful transaction of any kind
    commanded: tuple[int, ...] | None  # last ANGLE_SET written
    holding: bool  # a fault froze the command
    lost: bool  # too many consecutive failures
    fault: str | None  # the last fault message (names port, id, fix)


class _Rate:
    def __init__(self, window: int = 400):
        self.t = collections.deque(maxlen=window)
        self.count = 0

    def mark(self, t: float) -> None:
        self.t.append(t)
        self.count += 1

    def hz(self, now: float, span_s: float = 2.0) -> float:
        recent = [x for x in self.t if now - x <= span_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(1e-9, recent[-1] - recent[0])


@dataclass
class _State:
    angles: tuple[int, ...] | None = None
    forces_g: tuple[int, ...] | None = None
    status: tuple[int, ...] | None = None
    error: tuple[int, ...] | None = None
    t_forces_s: float | None = None
    t_ok_s: float | None = None
    commanded: tuple[int, ...] | None = None
    holding: bool = False
    lost: bool = False
    fault: str | None = None
    failures: int = 0
    counters: collections.Counter = field(default_factory=collections.Counter)


class HandBus:
    """Runs the RH56 bus on a thread: write every cycle, interleave reads, measure rates."""

    def __init__(self, hand: RH56, config: HandBusConfig | None = None, latency_samples: int = 200_000):
        self.hand = hand
        self.config = config or HandBusConfig()
        self.config.validate()
        self._cond = threading.Condition()
        self._target: tuple[float, ...] | None = None
        self._target_src_t: float | None = None
        self._new = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._st = _State()
        self._listeners: list[Callable[[HandFeedback], None]] = []
        self._ramp_from: tuple[float, ...] | None = None
        self._ramp_t0: float | None = None
        self._writes = _Rate()
        self._force_reads = _Rate()
        self._t_start: float | None = None
        self._clear_requested = False
        # glove frame arrival (source time) -> ANGLE_SET bytes handed to the port, seconds
        self.latencies_s: collections.deque = collections.deque(maxlen=latency_samples)
        # command() call -> those bytes: the part spent waiting for the bus thread / a read in flight
        self.bus_wait_s: collections.deque = collections.deque(maxlen=latency_samples)
        # what the bus was doing when each of those commands came: "read", "write", "clear" or ""
        self.bus_wait_during: collections.deque = collections.deque(maxlen=latency_samples)
        self._target_cmd_t: float | None = None
        self._target_during = ""
        # (device_t_s, host_t_s) of every command since the bus thread last looked
        self._frames: list[tuple[float, float]] = []
        self.clock = FrameClock(self.config.clock_window, self.config.early_quantile, self.config.read_margin_s)

    # -- control ------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        if not self.hand.is_connected:
            self.hand.connect()
        self._ramp_from = tuple(float(a) for a in self.hand.read_angles())
        self._st.angles = tuple(int(a) for a in self._ramp_from)
        self._st.t_ok_s = time.monotonic()
        self._t_start = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rh56-bus", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
            deadline = time.monotonic() + 2.0
            while self._claimed and time.monotonic() < deadline:
                self._cond.wait(0.05)  # a write on a caller's thread finishes first
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> HandBus:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def command(
        self, angles: Sequence[float], source_t_s: float | None = None, device_t_s: float | None = None
    ) -> None:
        """Set the newest target (6 values 0..1000, clamped on write); wakes the bus.

        `source_t_s` is the glove frame's host arrival (time.monotonic), `device_t_s`
        the glove's own sampling time of it: with both, reads are placed between
        frames by `FrameClock`; with only `source_t_s` the arrivals stand in for it.
        """
        if len(angles) != c.N_DOF:
            raise ValueError(f"RH56 command needs {c.N_DOF} angles, got {len(angles)}")
        with self._cond:
            self._target = tuple(float(a) for a in angles)
            self._target_src_t = source_t_s
            self._target_cmd_t = time.monotonic()
            if source_t_s is not None and len(self._frames) < 1000:
                self._frames.append((source_t_s if device_t_s is None else device_t_s, source_t_s))
            self._target_during = self._in_transaction
            if self._in_transaction:
                self._st.counters["commands_during_transaction"] += 1
                self._st.counters[f"commands_during_{self._in_transaction}"] += 1
            if not (
                self.config.write_on_caller
                and self._parked
                and not self._claimed
                and not self._clear_requested
                and not self._stop.is_set()
            ):
                self._new = True
                self._cond.notify()
                return
            # The bus thread is parked: write on this thread, with no thread hand-off.
            self._claimed = True
            self._st.counters["caller_writes"] += 1
            target, src_t, cmd_t = self._target, source_t_s, self._target_cmd_t
        try:
            self._do(lambda: self._write(target, src_t, cmd_t, ""), "write")
        finally:
            with self._cond:
                self._claimed = False
                self._caller_wrote = True  # the bus thread notes the frame and places the read
                self._cond.notify()

    def clear_fault(self) -> None:
        """Ask the bus thread to write CLEAR_ERROR and resume following commands."""
        with self._cond:
            self._clear_requested = True
            self._cond.notify()

    def add_listener(self, fn: Callable[[HandFeedback], None]) -> None:
        """Called on the bus thread after every good force read."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[HandFeedback], None]) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def feedback(self) -> HandFeedback:
        s = self._st
        return HandFeedback(
            s.angles, s.forces_g, s.status, s.error, s.t_forces_s, s.t_ok_s, s.commanded, s.holding, s.lost, s.fault
        )

    @property
    def stats(self) -> dict:
        now = time.monotonic()
        elapsed = now - self._t_start if self._t_start else 0.0
        return {
            "writes": self._writes.count,
            "force_reads": self._force_reads.count,
            "write_hz": round(self._writes.hz(now), 1),
            "force_read_hz": round(self._force_reads.hz(now), 1),
            "mean_write_hz": round(self._writes.count / elapsed, 1) if elapsed else 0.0,
            "mean_force_read_hz": round(self._force_reads.count / elapsed, 1) if elapsed else 0.0,
            "frame_period_ms": (round(self.clock.period_s * 1e3, 3) if self.clock.period_s is not None else None),
            "early_margin_ms": round(self.clock.early_s * 1e3, 3),
            **dict(self._st.counters),
            **{f"hand_{k}": v for k, v in self.hand.counters.items()},
        }

    # -- bus thread ---------------------------------------------------------------
    def _run(self) -> None:
        i = 0
        pattern = self.config.read_pattern
        last_read_t = 0.0
        while not self._stop.is_set():
            with self._cond:
                if (
                    not self._new
                    and not self._clear_requested
                    and not self._caller_wrote
                    and not (self.config.fill_idle_reads and self._room_for_a_read())
                ):
                    self._parked = True  # command() may write on its own thread meanwhile
                    self._cond.wait(self.config.idle_period_s)
                    self._parked = False
                while self._claimed and not self._stop.is_set():
                    self._cond.wait(0.05)  # a caller is writing: wait for it, then read
                if self._stop.is_set():
                    break
                caller_wrote, self._caller_wrote = self._caller_wrote, False
                new = self._new
                target, src_t, cmd_t = self._target, self._target_src_t, self._target_cmd_t
                during = self._target_during
                self._new = False
                frames, self._frames = self._frames, []
                clear = self._clear_requested
                self._clear_requested = False
            if clear:
                self._do(self._clear, "clear")
            if new or caller_wrote or (target is not None and self._idle_write_due()):
                if new or not caller_wrote:
                    self._do(  # the lambda runs at once, inside this iteration
                        lambda: self._write(target, src_t if new else None, cmd_t if new else None, during),  # noqa: B023
                        "write",
                    )
                for dev_t, host_t in frames:
                    self.clock.note_frame(dev_t, host_t)
                if (
                    (new or caller_wrote)
                    and not self._room_for_a_read()
                    and time.monotonic() - last_read_t < self.config.max_read_gap_s
                ):
                    # The next glove frame is due before a read would end: keep the bus free.
                    self._st.counters["reads_deferred"] += 1
                    continue
            t0 = time.monotonic()
            self._do(lambda: self._read(pattern[i % len(pattern)]), "read")  # noqa: B023 (runs at once)
            last_read_t = time.monotonic()
            self._read_s = 0.8 * self._read_s + 0.2 * (last_read_t - t0)
            i += 1

    # Reads are placed so that a new command does not wait for the bus (see FrameClock).
    _read_s = 0.0025  # EWMA of one read transaction

    def _room_for_a_read(self) -> bool:
        """True if a read started now ends, with margin, before the next glove frame."""
        return self.clock.read_fits(time.monotonic(), self._read_s)

    def _idle_write_due(self) -> bool:
        last = self._writes.t[-1] if self._writes.t else None
        return last is None or time.monotonic() - last >= self.config.idle_period_s

    _in_transaction = ""  # the kind of transaction on the wire, "" when idle
    _parked = False  # the bus thread waits for work (guarded by _cond)
    _claimed = False  # command() is writing on the caller's thread (guarded by _cond)
    _caller_wrote = False  # ... and has written; the bus thread places the read next

    def _do(self, fn, kind: str) -> None:
        st = self._st
        self._in_transaction = kind
        try:
            fn()
        except RH56Error as exc:
            st.failures += 1
            st.counters[type(exc).__name__] += 1
            st.fault = str(exc)
            if st.failures >= self.config.max_consecutive_failures and not st.lost:
                st.lost = True
                log.error("%s (%d failures in a row; hand considered lost)", exc, st.failures)
            else:
                log.debug("%s", exc)
        else:
            st.failures = 0
            st.t_ok_s = time.monotonic()
        finally:
            self._in_transaction = ""
        if not st.failures:
            if st.lost:
                st.lost = False
                log.warning("RH56 on %s answers again", self.hand.port)

    def _clear(self) -> None:
        self.hand.clear_error()
        st = self._st
        st.holding = False
        st.fault = None
        st.error = None
        log.info("RH56 on %s: errors cleared, following commands again", self.hand.port)

    def _write(
        self, target: tuple[float, ...], src_t: float | None, cmd_t: float | None = None, during: str = ""
    ) -> None:
        st = self._st
        if st.holding:
            if st.commanded is None:
                return  # faulted before any command: send nothing
            out = st.commanded  # hold the last safe command
            src_t = None
        else:
            now = time.monotonic()
            if self._ramp_t0 is None:
                self._ramp_t0 = now
            frac = 1.0 if self.config.ramp_s <= 0 else (now - self._ramp_t0) / self.config.ramp_s
            if frac < 1.0 and self._ramp_from is not None:
                out = tuple(a + (b - a) * max(0.0, frac) for a, b in zip(self._ramp_from, target))
            else:
                out = target
        written = self.hand.set_angles(out)
        tx = self.hand.last_tx_t_s
        st.commanded = written
        self._writes.mark(tx)
        if src_t is not None and tx is not None:
            self.latencies_s.append(tx - src_t)
            if cmd_t is not None:
                self.bus_wait_s.append(tx - cmd_t)
                self.bus_wait_during.append(during)

    def _read(self, what: str) -> None:
        st = self._st
        values = self.hand.read_register(READS[what])
        now = time.monotonic()
        if what == "forces":
            st.forces_g = values
            st.t_forces_s = now
            self._force_reads.mark(now)
            fb = self.feedback()
            for fn in self._listeners:
                try:
                    fn(fb)
                except Exception:  # a listener must not stop the bus
                    log.exception("hand feedback listener failed")
        elif what == "angles":
            st.angles = values
        elif what == "status":
            st.status = values
        elif what == "error":
            st.error = values
            if any(values) and not st.holding:
                st.holding = True
                exc = self.hand.fault_error(values)
                st.fault = str(exc)
                st.counters["faults"] += 1
                log.error("%s", exc)
