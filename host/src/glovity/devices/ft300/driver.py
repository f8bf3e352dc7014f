"""Robotiq FT300 driver: Modbus identify, 100 Hz stream, resync, stall restart, staleness.

Sequence (device facts sheet, FT300; mirrors what the ROS driver does):
open 19200 8N1 -> listen for an existing stream and jam it (0xFF burst, wait
for silence) -> FC03 register 500 must start with 'F' -> read firmware
(500..502), serial (510..513) and production year (514) -> FC16 register
410 = 0x0200 (8-byte echo, or an observed stream) -> reader thread parses
frames (CRC checked, one-byte resync). If no valid frame arrives for
`restart_after_s`, the reader jams and restarts the stream. `is_stale()` is
true once no valid frame has arrived for `stale_after_s`.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np

from glovity.devices.ft300 import codec
from glovity.errors import ConfigError, DeviceError, DeviceNotFound, StaleStream

log = logging.getLogger(__name__)

DEVICE = "Robotiq FT300"
SATURATION_FORCE_N = 300.0  # rated range; UNCONFIRMED from the manual
SATURATION_TORQUE_NM = 30.0


@dataclass
class FT300Config:
    port: str | None = None  # None: find by USB VID:PID (FTDI adapters)
    baud: int = 19200
    slave_id: int = 9
    stale_after_s: float = 0.05  # no valid frame for this long => stale fault
    restart_after_s: float = 0.5  # stalled stream: jam + restart the stream after this long
    reply_timeout_s: float = 0.25  # one Modbus reply
    modbus_retries: int = 3
    listen_s: float = 0.05  # listen this long for a running stream before jamming (> FTDI latency timer)
    quiet_s: float = 0.08  # stream counts as stopped after this long without a byte (ROS: 80 ms)
    stop_timeout_s: float = 2.0  # give up jamming after this long
    saturation_force_n: float = SATURATION_FORCE_N  # |F| at or above: sample flagged saturated
    saturation_torque_nm: float = SATURATION_TORQUE_NM
    max_latency_timer_ms: int = 2  # warn when the FTDI latency timer delays frames more than this

    def validate(self) -> None:
        if self.baud <= 0:
            raise ConfigError(f"baud: must be > 0, got {self.baud}")
        if not 1 <= self.slave_id <= 247:
            raise ConfigError(f"slave_id: must be 1..247, got {self.slave_id}")
        for name in ("stale_after_s", "restart_after_s", "reply_timeout_s", "listen_s", "quiet_s", "stop_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)}")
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


class FT300:
    """One FT300 on a serial port (or a twin on a pty)."""

    def __init__(self, config: FT300Config | None = None) -> None:
        self.config = config or FT300Config()
        self.config.validate()
        self.port: str | None = self.config.port
        self.serial_number = ""
        self.firmware = ""
        self.production_year = 0
        self._ser = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._write_lock = threading.Lock()
        self._listeners: list[Callable[[WrenchSample], None]] = []
        self._latest: WrenchSample | None = None
        self._parser = codec.StreamParser()
        self._times: deque[float] = deque(maxlen=256)
        self._restarts = 0
        self._saturated = 0
        self._listener_errors = 0
        self._last_valid_s = 0.0
        self._last_restart_s = 0.0
        self._seq = 0

    # -- lifecycle --------------------------------------------------------
    def __enter__(self) -> FT300:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def connect(self) -> None:
        import serial

        if self._ser is not None:
            return
        cfg = self.config
        if self.port is None:
            self.port = find_ft300_port(cfg)
        try:
            self._ser = serial.serial_for_url(
                self.port, baudrate=cfg.baud, bytesize=8, parity="N", stopbits=1, timeout=0.01, write_timeout=1.0
            )
        except (serial.SerialException, OSError) as exc:
            raise DeviceNotFound(
                f"{DEVICE}: cannot open {self.port}: {exc}. Check the cable and that you are in the "
                "dialout group (sudo usermod -aG dialout $USER, then log in again), or pass --port"
            ) from exc
        warning = check_latency_timer(self.port, cfg.max_latency_timer_ms)
        if warning:
            log.warning("%s", warning)
        try:
            self._stop_stream()
            time.sleep(0.02)
            try:
                self._identify()
            except DeviceNotFound:
                raise
            except DeviceError:
                # a stream we did not hear (adapter latency) garbles Modbus: jam for sure, retry once
                log.info("%s on %s: no clean Modbus reply; jamming and retrying", DEVICE, self.port)
                self._stop_stream(force=True)
                time.sleep(0.02)
                self._identify()
            self._start_stream()
        except BaseException:
            self._ser.close()
            self._ser = None
            raise
        now = time.monotonic()
        self._last_valid_s = now
        self._last_restart_s = now
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name="ft300-reader", daemon=True)
        self._thread.start()
        log.info("%s %s firmware %s on %s: streaming", DEVICE, self.serial_number, self.firmware, self.port)

    def close(self) -> None:
        """Stop the reader, jam the stream (the sensor goes back to Modbus), close the port."""
        self._stop.set()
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
                if left <= 0 or self._ser is None:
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
        times = [t for t in list(self._times) if now - t <= 1.0]
        rate = 0.0
        if len(times) >= 2 and times[-1] > times[0]:
            rate = (len(times) - 1) / (times[-1] - times[0])
        p = self._parser
        return {
            "frames": p.frames,
            "rate_hz": rate,
            "crc_errors": p.crc_errors,
            "resyncs": p.resyncs,
            "dropped_bytes": p.dropped_bytes,
            "restarts": self._restarts,
            "saturated_frames": self._saturated,
            "listener_errors": self._listener_errors,
            "stale": self.is_stale(now),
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
        """Jam any running stream and wait until the line stays quiet for quiet_s."""
        cfg = self.config
        self._ser.reset_input_buffer()
        if not self._read_for(cfg.listen_s) and not force:
            return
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
        self._parser.feed(leftover)  # stream bytes that came with the echo

    # -- reader thread ----------------------------------------------------
    def _reader(self) -> None:
        cfg = self.config
        ser = self._ser
        while not self._stop.is_set():
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except Exception as exc:
                if self._stop.is_set():
                    break
                log.error("%s on %s: read failed: %s; reopen the device", DEVICE, self.port, exc)
                time.sleep(0.05)
                continue
            now = time.monotonic()
            if chunk:
                for frame in self._parser.feed(chunk):
                    self._publish(frame, now)
            if now - self._last_valid_s > cfg.restart_after_s and now - self._last_restart_s > cfg.restart_after_s:
                self._restart_stream()

    def _publish(self, frame: codec.StreamFrame, now: float) -> None:
        cfg = self.config
        w = np.array(frame.wrench, dtype=float)
        sat = bool(np.any(np.abs(w[:3]) >= cfg.saturation_force_n) or np.any(np.abs(w[3:]) >= cfg.saturation_torque_nm))
        if sat:
            self._saturated += 1
        self._seq += 1
        sample = WrenchSample(w, now, self._seq, sat)
        self._last_valid_s = now
        self._times.append(now)
        with self._cond:
            self._latest = sample
            self._cond.notify_all()
        for fn in list(self._listeners):
            try:
                fn(sample)
            except Exception:
                self._listener_errors += 1
                log.exception("%s: wrench listener failed", DEVICE)

    def _restart_stream(self) -> None:
        """Stalled stream: jam (in case it is half alive), then ask for the stream again."""
        self._restarts += 1
        self._last_restart_s = time.monotonic()
        log.warning(
            "%s on %s: no valid frame for %.0f ms; restarting the stream (restart #%d)",
            DEVICE,
            self.port,
            1000 * (self._last_restart_s - self._last_valid_s),
            self._restarts,
        )
        try:
            self._write(codec.jam_signal())
            # wait for the line to go quiet, bounded so a dead sensor does not block the reader
            t_end = time.monotonic() + 0.3
            quiet_since = time.monotonic()
            while time.monotonic() < t_end and time.monotonic() - quiet_since < 0.03:
                if self._ser.read(max(1, self._ser.in_waiting)):
                    quiet_since = time.monotonic()
            self._ser.reset_input_buffer()
            self._parser.reset()
            self._write(codec.start_stream_request(self.config.slave_id))
        except Exception as exc:
            log.error("%s on %s: stream restart failed: %s", DEVICE, self.port, exc)


def probe_ft300(port: str, config: FT300Config | None = None) -> bool:
    """True when `port` carries an FT300: valid stream frames, or register 500 starting with 'F'.

    Opens the port exclusively and briefly; leaves a streaming sensor streaming.
    """
    import serial

    cfg = config or FT300Config()
    try:
        ser = serial.Serial(port, cfg.baud, timeout=0.01, exclusive=True)
    except (serial.SerialException, OSError, ValueError):
        return False
    try:
        parser = codec.StreamParser()
        t_end = time.monotonic() + max(cfg.listen_s, 0.05)
        while time.monotonic() < t_end and not parser.frames:
            parser.feed(ser.read(max(1, ser.in_waiting)))
        if parser.frames:
            return True
        ser.reset_input_buffer()
        ser.write(codec.read_holding_request(codec.REG_FIRMWARE, 1, cfg.slave_id))
        buf = bytearray()
        t_end = time.monotonic() + cfg.reply_timeout_s
        while time.monotonic() < t_end and len(buf) < codec.read_reply_len(1):
            buf += ser.read(max(1, ser.in_waiting))
        try:
            return codec.parse_read_reply(bytes(buf), 1, cfg.slave_id)[0] >> 8 == ord("F")
        except codec.CodecError:
            return False
    finally:
        ser.close()


def find_ft300_port(config: FT300Config | None = None, candidates: list[str] | None = None) -> str:
    """The FT300's port among the FTDI adapters; several adapters (U2D2, RH56) are probed.

    `candidates` overrides the USB VID:PID scan (tests, or a list of ports to try).
    """
    from glovity.devices.usb import FTDI, FTDI_FT232R, find_port, matching_ports

    hint = "The FT300 connects through its USB-RS485 (FTDI) adapter"
    if candidates is None:
        ids = [FTDI_FT232R, FTDI]
        candidates = matching_ports(ids)
        if len(candidates) <= 1:
            return find_port(ids, "Robotiq FT300", hint=hint)  # the single match, or its error
    found = [p for p in candidates if probe_ft300(p, config)]
    if len(found) == 1:
        return found[0]
    if not found:
        raise DeviceNotFound(
            f"no Robotiq FT300 answered on {', '.join(candidates) or 'no port'} (19200 8N1, Modbus slave 9). "
            "Check its power and RS-485 wiring, close other programs using the port, or pass --port PATH"
        )
    raise DeviceNotFound(f"more than one Robotiq FT300 found ({', '.join(found)}); pass --port PATH to choose")


SYSFS_USB_SERIAL = "/sys/bus/usb-serial/devices"


def check_latency_timer(port: str, max_ms: int = 2, sysfs_root: str = SYSFS_USB_SERIAL) -> str | None:
    """Warning text with the exact fix when the port's FTDI latency timer exceeds max_ms (None if fine/unknown).

    The FTDI chip holds a partly filled USB packet for its latency timer (16 ms
    by default), so 100 Hz frames arrive late and in bursts.
    """
    tty = os.path.basename(os.path.realpath(port))
    path = os.path.join(sysfs_root, tty, "latency_timer")
    try:
        with open(path) as fh:
            value = int(fh.read().strip())
    except (OSError, ValueError):
        return None  # a pty, a non-FTDI adapter or no sysfs: nothing to check
    if value <= max_ms:
        return None
    return (
        f"{DEVICE} on {port}: USB latency timer is {value} ms, so wrench frames arrive up to {value} ms late "
        f"and in bursts. Fix: echo 1 | sudo tee {path}  (permanent: a udev rule "
        'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1")'
    )
