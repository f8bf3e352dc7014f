"""Robotiq FT300 driver: Modbus identify, 100 Hz stream, resync, stall restart, staleness, reconnect.

Sequence (device facts sheet, FT300; mirrors what the ROS driver does):
open 19200 8N1 (exclusively: a second program is refused, naming this one's
PID) -> listen for an existing stream (valid frames) and jam it (0xFF burst,
wait for silence) -> FC03 register 500 must start with 'F' -> read firmware
(500..502), serial (510..513) and production year (514) -> FC16 register 410
= 0x0200 (8-byte echo, or an observed stream) -> reader thread parses frames
(CRC checked, one-byte resync). Until register 500 has answered, only reads
go to the port: FC16 (and the jam, unless valid stream frames were heard) is
never sent to an adapter that is not known to be an FT300.

Fault model (glovity.devices.health, `self.health`): no valid frame for
`stale_after_s` -> STALE (the message says whether the line was silent or
carried corrupt bytes); the port failing (OSError, SerialException, termios
error) -> LOST, and the reader reopens the same path every
`reconnect_interval_s` and runs the start-up sequence again (a power-cycled
sensor comes back in Modbus mode) -> OK. A sensor with another serial number
on that path is a FAULT (its tare would be wrong). If no valid frame arrives
for `restart_after_s`, the reader jams and restarts the stream.
"""

from __future__ import annotations

import logging
import termios
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from glovity.config import bounded, check_fields
from glovity.devices.ft300 import codec
from glovity.devices.health import Health, LinkState, exc_text
from glovity.errors import ConfigError, DeviceBusy, DeviceError, DeviceNotFound, StaleStream

log = logging.getLogger(__name__)

DEVICE = "Robotiq FT300"
SATURATION_FORCE_N = 300.0  # rated range; UNCONFIRMED from the manual
SATURATION_TORQUE_NM = 30.0
FIX_OPEN = (
    "Check the cable and that you are in the dialout group (sudo usermod -aG dialout $USER, then log in again), "
    "or pass --port"
)
FIX_LOST = (
    "Check the FT300's USB-RS485 adapter and its 24 V supply; the driver reopens the same port when it comes back"
)


def _transport_errors() -> tuple[type[BaseException], ...]:
    import serial

    return (OSError, termios.error, serial.SerialException)


class _StreamHeard(DeviceError):
    """Valid stream frames arrived while a Modbus reply was expected: the sensor is streaming."""


@dataclass
class FT300Config:
    port: str | None = None  # None: the adapter assigned by `glovity ports --assign`, else the only FTDI one
    baud: int = bounded(19200, 1200, 115200, "bps")
    slave_id: int = bounded(9, 1, 247)
    stale_after_s: float = bounded(0.05, 0.015, 0.5, "s")  # no valid frame for this long => stale
    restart_after_s: float = bounded(0.5, 0.05, 10.0, "s")  # stalled stream: jam + restart after this long
    reply_timeout_s: float = bounded(0.25, 0.01, 2.0, "s")  # one Modbus reply
    modbus_retries: int = bounded(3, 1, 10)
    listen_s: float = bounded(0.05, 0.005, 1.0, "s")  # listen this long for a running stream (> FTDI latency)
    quiet_s: float = bounded(0.08, 0.01, 1.0, "s")  # stream stopped after this long without a byte (ROS: 80 ms)
    stop_timeout_s: float = bounded(2.0, 0.1, 10.0, "s")  # give up jamming after this long
    saturation_force_n: float = bounded(SATURATION_FORCE_N, 1.0, SATURATION_FORCE_N, "N")  # |F| at or above
    saturation_torque_nm: float = bounded(SATURATION_TORQUE_NM, 0.1, SATURATION_TORQUE_NM, "N*m")
    max_latency_timer_ms: int = bounded(2, 0, 255, "ms")  # warn when the FTDI latency timer is above this
    reconnect: bool = True  # reopen the same port when the sensor comes back
    reconnect_interval_s: float = bounded(0.25, 0.05, 5.0, "s")

    def validate(self) -> None:
        check_fields(self)
        if self.restart_after_s < self.stale_after_s:
            raise ConfigError(
                f"restart_after_s ({self.restart_after_s}) must be >= stale_after_s ({self.stale_after_s})"
            )


@dataclass
class WrenchSample:
    wrench: np.ndarray  # shape (6,), [fx_n, fy_n, fz_n, tx_nm, ty_nm, tz_nm], raw sensor frame
    t_s: float  # time.monotonic() when the frame's last byte was parsed
    seq: int  # count of valid frames since connect
    saturated: bool = False  # some axis at or beyond the rated range
    # a newer valid frame came in the same read: a controller can skip this one (a recorder keeps it)
    superseded: bool = False


class FT300:
    """One FT300 on a serial port (or a twin on a pty)."""

    def __init__(self, config: FT300Config | None = None) -> None:
        self.config = config or FT300Config()
        self.config.validate()
        self.port: str | None = self.config.port
        self.health = Health(DEVICE, self.port or "")
        self.serial_number = ""
        self.firmware = ""
        self.production_year = 0
        self._ser = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._write_lock = threading.Lock()
        self._stats_lock = threading.Lock()  # parser counters and arrival times, read by other threads
        self._listeners: list[Callable[[WrenchSample], None]] = []
        self._latest: WrenchSample | None = None
        self._parser = codec.StreamParser()
        self._times: deque[float] = deque(maxlen=256)
        self._restarts = 0
        self._saturated = 0
        self._listener_errors = 0
        self._last_valid_s = 0.0
        self._last_restart_s = 0.0
        self._bad_at_last_valid = (0, 0)  # (dropped bytes, crc errors) when the last valid frame arrived
        self._seq = 0
        self._next_reconnect = 0.0
        self._last_reconnect_error = ""
        self._open = False  # connect() succeeded and close() was not called

    # -- lifecycle --------------------------------------------------------
    def __enter__(self) -> FT300:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def connect(self) -> None:
        if self._open:
            return
        cfg = self.config
        if self.port is None:
            self.port = find_ft300_port(cfg)
        self.health.set_port(self.port)
        self._ser = self._open_port()
        from glovity.devices.usb import check_latency_timer

        warning = check_latency_timer(
            self.port, cfg.max_latency_timer_ms, DEVICE, "wrench frames arrive that late and in bursts"
        )
        if warning:
            log.warning("%s", warning)
        try:
            self._start_up()
        except BaseException:
            self._ser.close()
            self._ser = None
            raise
        self._open = True
        self.health.ok()
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name="ft300-reader", daemon=True)
        self._thread.start()
        log.info("%s %s firmware %s on %s: streaming", DEVICE, self.serial_number, self.firmware, self.port)

    def _open_port(self):
        from glovity.devices.ports import open_serial

        cfg = self.config
        return open_serial(
            self.port,
            DEVICE,
            FIX_OPEN,
            baudrate=cfg.baud,
            bytesize=8,
            parity="N",
            stopbits=1,
            timeout=0.01,
            write_timeout=1.0,
        )

    def _start_up(self) -> None:
        """Stop a running stream, identify (reads only), read the identity, start the stream."""
        self._stop_stream()
        time.sleep(0.02)
        try:
            self._identify()
        except _StreamHeard:
            # a stream we did not hear (adapter latency) garbled the reply: it is an FT300; jam and retry once
            log.info("%s on %s: stream frames instead of a Modbus reply; jamming and retrying", DEVICE, self.port)
            self._stop_stream(force=True)
            time.sleep(0.02)
            self._identify()
        self._start_stream()
        now = time.monotonic()
        self._last_valid_s = now
        self._last_restart_s = now

    def close(self) -> None:
        """Stop the reader, jam the stream (the sensor goes back to Modbus), close the port."""
        self._stop.set()
        self._open = False
        if self._thread is not None:
            if self._thread is not threading.current_thread():  # close() from a listener: no self-join
                self._thread.join(timeout=2.0)
            self._thread = None
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.write(codec.jam_signal())
                ser.flush()
            except Exception as exc:  # leaving anyway; the sensor keeps streaming harmlessly
                log.warning("%s on %s: could not send the stream stop: %s", DEVICE, self.port, exc)
            try:
                ser.close()
            except Exception:
                pass
        if self.health.state not in (LinkState.LOST, LinkState.FAULT):
            self.health.closed()
        with self._cond:
            self._cond.notify_all()

    # -- data -------------------------------------------------------------
    def latest(self) -> WrenchSample | None:
        return self._latest

    def wait_sample(self, timeout_s: float) -> WrenchSample | None:
        """The next sample newer than the current one, or None after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seq0 = self._latest.seq if self._latest is not None else 0
            while True:
                s = self._latest
                if s is not None and s.seq > seq0:
                    return s
                left = deadline - time.monotonic()
                if left <= 0 or not self._open:
                    return None
                self._cond.wait(left)

    def add_listener(self, fn: Callable[[WrenchSample], None]) -> None:
        """Call fn(sample) on the reader thread for every valid frame (keep it short)."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[WrenchSample], None]) -> None:
        try:
            self._listeners.remove(fn)
        except ValueError:
            pass

    def is_stale(self, now_s: float | None = None) -> bool:
        s = self._latest
        if s is None or self._ser is None:
            return True
        now = time.monotonic() if now_s is None else now_s
        return now - s.t_s > self.config.stale_after_s

    def require_fresh(self) -> WrenchSample:
        """The latest sample, or StaleStream naming the port and the fix."""
        s = self._latest
        if self.is_stale() or s is None:
            age = "no frame yet" if s is None else f"last valid frame {1000 * (time.monotonic() - s.t_s):.0f} ms ago"
            raise StaleStream(
                f"{DEVICE} on {self.port}: stream stale ({age}, budget "
                f"{1000 * self.config.stale_after_s:.0f} ms); check the RS-485 cable and power"
            )
        return s

    @property
    def stats(self) -> dict:
        now = time.monotonic()
        with self._stats_lock:
            times = [t for t in self._times if now - t <= 1.0]
            p = self._parser
            counts = {
                "frames": p.frames,
                "crc_errors": p.crc_errors,
                "resyncs": p.resyncs,
                "dropped_bytes": p.dropped_bytes,
            }
        rate = 0.0
        if len(times) >= 2 and times[-1] > times[0]:
            rate = (len(times) - 1) / (times[-1] - times[0])
        h = self.health.snapshot()
        return {
            **counts,
            "rate_hz": rate,
            "restarts": self._restarts,
            "saturated_frames": self._saturated,
            "listener_errors": self._listener_errors,
            "stale": self.is_stale(now),
            "health": h.state.value,
            "losses": h.losses,
            "recoveries": h.recoveries,
        }

    # -- Modbus (stream stopped) -----------------------------------------
    def _write(self, data: bytes) -> None:
        with self._write_lock:
            self._ser.write(data)

    def _read_for(self, duration_s: float) -> bytes:
        out = bytearray()
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            out += self._ser.read(max(1, self._ser.in_waiting))
        return bytes(out)

    def _stop_stream(self, force: bool = False) -> None:
        """Jam a running stream and wait until the line stays quiet for quiet_s.

        The jam goes out only when valid stream frames were heard (or `force`, after frames were seen in
        a Modbus reply): bytes that are not FT300 frames mean this is not an FT300's port, and nothing
        is written to it."""
        cfg = self.config
        self._ser.reset_input_buffer()
        heard = self._read_for(cfg.listen_s)
        if not heard and not force:
            return
        if not force:
            probe = codec.StreamParser()
            probe.feed(heard)
            if not probe.frames:
                more = self._read_for(max(cfg.listen_s, 0.03))  # a frame is 8.3 ms on the wire at 19200
                probe.feed(more)
                heard += more
            if not probe.frames:
                raise DeviceNotFound(
                    f"{DEVICE}: {len(heard)} bytes arrived on {self.port} but no FT300 stream frame "
                    f"({cfg.baud} 8N1, CRC-checked); this does not look like the FT300's adapter, so nothing "
                    "was sent to it. Pass --port for the right adapter, or run `glovity ports --assign`"
                )
        log.info("%s on %s: stream running; sending the stop jam", DEVICE, self.port)
        deadline = time.monotonic() + cfg.stop_timeout_s
        while time.monotonic() < deadline:
            self._write(codec.jam_signal())
            if not self._read_for(cfg.quiet_s):
                return
            # bytes that were in flight arrive after the jam; listen once more before resending
            if not self._read_for(cfg.quiet_s):
                return
        raise DeviceError(
            f"{DEVICE} on {self.port}: the data stream does not stop when jammed with 0xFF; "
            "power-cycle the sensor, and check that nothing else is using the port"
        )

    def _transact(self, request: bytes, reply_len: int, what: str) -> bytes:
        cfg = self.config
        for attempt in range(cfg.modbus_retries):
            self._ser.reset_input_buffer()
            self._write(request)
            buf = bytearray()
            deadline = time.monotonic() + cfg.reply_timeout_s
            while time.monotonic() < deadline:
                buf += self._ser.read(max(1, self._ser.in_waiting))
                # exception reply: slave, fc|0x80, code, crc
                if len(buf) >= codec.EXCEPTION_REPLY_LEN and buf[1] & 0x80:
                    break
                if len(buf) >= reply_len:
                    break
            if buf:
                return bytes(buf)
            log.debug("%s on %s: %s: no reply (attempt %d)", DEVICE, self.port, what, attempt + 1)
        raise DeviceError(
            f"{DEVICE} on {self.port}: {what}: no reply after {cfg.modbus_retries} tries at {cfg.baud} baud, "
            f"slave {cfg.slave_id}. Check the RS-485 wiring and power, the baud rate and the port"
        )

    def _read_regs(self, address: int, count: int) -> list[int]:
        cfg = self.config
        req = codec.read_holding_request(address, count, cfg.slave_id)
        err = None
        for _ in range(cfg.modbus_retries):
            reply = self._transact(req, codec.read_reply_len(count), f"read register {address}")
            try:
                return codec.parse_read_reply(reply, count, cfg.slave_id)
            except codec.CodecError as exc:
                err = exc
                log.debug("%s on %s: register %d: bad reply %s (%s)", DEVICE, self.port, address, reply.hex(" "), exc)
                probe = codec.StreamParser()
                probe.feed(reply + self._read_for(0.03))
                if probe.frames:
                    raise _StreamHeard(
                        f"{DEVICE} on {self.port}: streaming while a Modbus reply was expected"
                    ) from None
        raise DeviceError(
            f"{DEVICE} on {self.port}: reading register {address} failed: {err}. "
            "Is this an FT300 (Modbus slave 9, 19200 8N1)?"
        )

    def _identify(self) -> None:
        r500 = self._read_regs(codec.REG_FIRMWARE, 1)[0]
        if (r500 >> 8) != ord("F"):
            raise DeviceNotFound(
                f"{DEVICE}: the device on {self.port} answered Modbus but register 500 is {r500:#06x} "
                "(an FT300 starts with 'F'); pass --port for the right adapter"
            )
        self.firmware = codec.decode_firmware(self._read_regs(codec.REG_FIRMWARE, 3))
        self.serial_number = codec.decode_serial(self._read_regs(codec.REG_SERIAL, 4))
        self.production_year = self._read_regs(codec.REG_PRODUCTION_YEAR, 1)[0]

    def _start_stream(self) -> None:
        """FC16 410 = 0x0200; accept the 8-byte echo or, failing that, an observed valid stream."""
        cfg = self.config
        req = codec.start_stream_request(cfg.slave_id)
        self._ser.reset_input_buffer()
        self._write(req)
        buf = bytearray()
        deadline = time.monotonic() + cfg.reply_timeout_s
        while time.monotonic() < deadline and len(buf) < codec.WRITE_REPLY_LEN:
            buf += self._ser.read(max(1, self._ser.in_waiting))
        try:
            codec.parse_write_reply(bytes(buf[: codec.WRITE_REPLY_LEN]), codec.REG_STREAM_SELECT, 1, cfg.slave_id)
            leftover = bytes(buf[codec.WRITE_REPLY_LEN :])
        except codec.CodecError:
            leftover = bytes(buf)
            probe = codec.StreamParser()
            probe.feed(leftover + self._read_for(0.1))
            if not probe.frames:
                raise DeviceError(
                    f"{DEVICE} on {self.port}: no echo to the stream start (FC16 register 410) and no "
                    "stream followed; power-cycle the sensor"
                ) from None
            leftover = b""
        with self._stats_lock:
            self._parser.reset()
            self._parser.feed(leftover)  # stream bytes that came with the echo

    # -- reader thread ----------------------------------------------------
    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                if self._ser is None:
                    self._stop.wait(0.02)
                    if self.config.reconnect and time.monotonic() >= self._next_reconnect:
                        self._try_reconnect()
                    continue
                self._read_once()
            except _transport_errors() as exc:
                if self._stop.is_set():
                    break
                self._lose(exc)
            except Exception as exc:  # a bug must not kill the stream silently: report it, keep going
                log.exception("%s on %s: reader failed", DEVICE, self.port)
                self.health.fault(f"{DEVICE} on {self.port}: internal error in the reader ({exc!r}); see the log")
                self._stop.wait(0.05)

    def _read_once(self) -> None:
        cfg = self.config
        ser = self._ser
        chunk = ser.read(max(1, ser.in_waiting))
        now = time.monotonic()
        if chunk:
            with self._stats_lock:
                frames = self._parser.feed(chunk)
            last = len(frames) - 1
            for i, frame in enumerate(frames):
                self._publish(frame, now, superseded=i < last)
        silent_s = now - self._last_valid_s
        if silent_s > cfg.stale_after_s and self.health.state is LinkState.OK:
            self.health.stale(self._stale_message(silent_s))
        if silent_s > cfg.restart_after_s and now - self._last_restart_s > cfg.restart_after_s:
            self._restart_stream()

    def _stale_message(self, silent_s: float) -> str:
        with self._stats_lock:
            dropped = self._parser.dropped_bytes - self._bad_at_last_valid[0]  # a partial frame is not corrupt
            crc = self._parser.crc_errors - self._bad_at_last_valid[1]
        head = f"{DEVICE} on {self.port}: no valid frame for {1000 * silent_s:.0f} ms"
        if dropped > 0 or crc > 0:
            return (
                f"{head}, but {dropped} corrupt bytes ({crc} CRC errors) arrived: line noise or another device "
                "talking. Check the RS-485 wiring, its ground and termination, and that this port is the FT300's"
            )
        return f"{head} (the line is silent): check the sensor's 24 V supply and RS-485 cable"

    def _lose(self, exc: BaseException) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
        self._next_reconnect = time.monotonic() + self.config.reconnect_interval_s
        msg = f"{DEVICE} on {self.port}: the port failed ({exc_text(exc)}). {FIX_LOST}"
        if self.health.lost(msg):
            log.error("%s", msg)  # once per loss, not once per read

    def _try_reconnect(self) -> None:
        self._next_reconnect = time.monotonic() + self.config.reconnect_interval_s
        old_serial = self.serial_number
        try:
            ser = self._open_port()
        except DeviceBusy as exc:
            self._note_reconnect_error(str(exc))
            return
        except DeviceError:
            return  # still unplugged: nothing new to say
        self._ser = ser
        try:
            self._start_up()
        except (DeviceError, *_transport_errors()) as exc:
            self._ser = None
            try:
                ser.close()
            except Exception:
                pass
            self._note_reconnect_error(f"{DEVICE} on {self.port}: reopened, but the start-up failed: {exc}")
            return
        if old_serial and self.serial_number != old_serial:
            msg = (
                f"{DEVICE} on {self.port}: a different sensor came back (serial {self.serial_number}, was "
                f"{old_serial}); its tare and mounting are not this run's. Restart the command to use it"
            )
            self.serial_number = old_serial
            self._ser = None
            try:
                ser.write(codec.jam_signal())
                ser.close()
            except Exception:
                pass
            self.health.fault(msg)
            log.error("%s", msg)
            self._stop.set()
            return
        self._last_reconnect_error = ""
        self.health.ok()
        log.warning("%s on %s: back (recovery #%d), streaming", DEVICE, self.port, self.health.snapshot().recoveries)

    def _note_reconnect_error(self, why: str) -> None:
        if why != self._last_reconnect_error:
            self._last_reconnect_error = why
            log.warning("%s", why)

    def _publish(self, frame: codec.StreamFrame, now: float, superseded: bool = False) -> None:
        cfg = self.config
        w = np.array(frame.wrench, dtype=float)
        sat = bool(np.any(np.abs(w[:3]) >= cfg.saturation_force_n) or np.any(np.abs(w[3:]) >= cfg.saturation_torque_nm))
        if sat:
            self._saturated += 1
        self._seq += 1
        sample = WrenchSample(w, now, self._seq, sat, superseded)
        self._last_valid_s = now
        with self._stats_lock:
            self._times.append(now)
            self._bad_at_last_valid = (self._parser.dropped_bytes, self._parser.crc_errors)
        with self._cond:
            self._latest = sample
            self._cond.notify_all()
        if self.health.state is LinkState.STALE:
            self.health.ok()
        for fn in list(self._listeners):
            try:
                fn(sample)
            except Exception:
                self._listener_errors += 1
                log.exception("%s: wrench listener failed", DEVICE)

    def _restart_stream(self) -> None:
        """Stalled stream: jam (in case it is half alive), then ask for the stream again. Transport errors
        propagate to the reader (the port is lost)."""
        self._restarts += 1
        self._last_restart_s = time.monotonic()
        log.warning(
            "%s on %s: no valid frame for %.0f ms; restarting the stream (restart #%d)",
            DEVICE,
            self.port,
            1000 * (self._last_restart_s - self._last_valid_s),
            self._restarts,
        )
        self._write(codec.jam_signal())
        # wait for the line to go quiet, bounded so a dead sensor does not block the reader
        t_end = time.monotonic() + 0.3
        quiet_since = time.monotonic()
        while time.monotonic() < t_end and time.monotonic() - quiet_since < 0.03:
            if self._ser.read(max(1, self._ser.in_waiting)):
                quiet_since = time.monotonic()
        self._ser.reset_input_buffer()
        with self._stats_lock:
            self._parser.reset()
        self._write(codec.start_stream_request(self.config.slave_id))


def find_ft300_port(config: FT300Config | None = None) -> str:
    """The FT300's port, found without writing a byte to any adapter: the one saved for it by
    `glovity ports --assign` (by USB serial number), else the only FTDI adapter not assigned to another
    device. connect() then identifies the sensor on that port with Modbus reads only."""
    from glovity.devices.usb import FTDI, FTDI_FT232R, resolve_port

    return resolve_port(
        "ft300",
        None,
        [FTDI_FT232R, FTDI],
        "Robotiq FT300",
        hint="The FT300 connects through its USB-RS485 (FTDI) adapter",
    )
