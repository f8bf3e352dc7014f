"""Forearm driver: four XL330 servos on dynamixel-sdk.

One GroupSyncWrite of all four goal positions per command; status (present
position, current, temperature, hardware error) by (fast) sync read at a lower
rate. Safety: the host clamps every command to the calibrated range and to a
slew rate, ramps the first command from the present position, writes the same
range into the servos' own Min/Max Position Limit registers, goes to neutral
and turns torque off on close (also on errors and Ctrl-C through the context
manager), and turns torque off and raises `ForearmHardwareError` (servo id and
error names) as soon as a servo reports a hardware error.

Note on limits: the XL330 enforces Min/Max Position Limit only in position mode
(3); in current-based position mode (5, the default) the registers are written
too but the servo does not apply them (devices.md 2.4), so the host clamp and
the goal-current cap are the guards there.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal
from collections.abc import Callable

import numpy as np

from glovity.devices.forearm import calibration as calib
from glovity.devices.forearm import protocol2 as p2
from glovity.devices.forearm import xl330
from glovity.errors import ConfigError, DeviceError, DeviceNotFound

log = logging.getLogger(__name__)

SDK_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)
SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")
_STATUS_START = xl330.ADDR_PRESENT_CURRENT  # 126 .. 146: current, velocity, position, ..., temperature
_STATUS_LEN = xl330.ADDR_PRESENT_TEMPERATURE + 1 - _STATUS_START  # 21 bytes


class ForearmHardwareError(DeviceError):
    """A servo reported a hardware error (its torque is off; only a reboot or power cycle clears it)."""

    def __init__(self, message: str, servo_id: int, bits: int):
        super().__init__(message)
        self.servo_id = servo_id
        self.bits = bits
        self.names = xl330.hardware_error_names(bits)


@dataclass
class ForearmConfig:
    port: str | None = None  # None: find the U2D2 by USB VID:PID
    baud: int = 1_000_000
    servo_ids: list[int] = field(default_factory=lambda: [1, 2, 3, 4])
    operating_mode: Literal["current_position", "position"] = "current_position"
    goal_current_ma: float = 300.0  # cap on how hard any servo presses (mode 5)
    current_unit_ma: float = xl330.CURRENT_UNIT_MA  # UNCONFIRMED (1 mA vs 2.69 mA)
    slew_deg_per_s: float = 360.0
    ramp_s: float = 1.0  # first move (and the move back after a stale stream)
    read_period_s: float = 0.1  # status sync read period
    fast_sync_read: bool = True
    return_delay_time_us: int | None = None  # None: leave as is (warn if > 0); a value: write it
    max_latency_timer_ms: int = 1
    neutral_settle_s: float = 0.5  # how long close() waits for the servos to reach neutral
    device_id: str | None = None  # calibration key; None: USB serial number of the adapter
    # Floor of the SDK's reply timeout (ms). None keeps the SDK's own (about 34 ms: 2 x its
    # 16 ms LATENCY_TIMER + 2 ms + wire time); raise it on a loaded host or a slow adapter.
    rx_timeout_floor_ms: float | None = None

    def validate(self) -> None:
        if self.baud not in xl330.BAUD_TO_CODE or self.baud not in SDK_BAUDS:
            raise ConfigError(
                f"baud: {self.baud} is not an XL330 baud rate "
                f"(valid: {', '.join(str(b) for b in sorted(xl330.BAUD_TO_CODE))})"
            )
        if len(self.servo_ids) != 4 or len(set(self.servo_ids)) != 4:
            raise ConfigError(f"servo_ids: need four distinct ids, got {self.servo_ids}")
        if not all(0 <= i <= p2.MAX_ID for i in self.servo_ids):
            raise ConfigError(f"servo_ids: ids must be 0..{p2.MAX_ID}, got {self.servo_ids}")
        if not 0 < self.goal_current_ma <= xl330.CURRENT_LIMIT_MAX * self.current_unit_ma:
            raise ConfigError(f"goal_current_ma: must be in (0, {xl330.CURRENT_LIMIT_MAX * self.current_unit_ma:g}]")
        if self.current_unit_ma <= 0:
            raise ConfigError("current_unit_ma: must be > 0")
        if self.slew_deg_per_s <= 0:
            raise ConfigError("slew_deg_per_s: must be > 0")
        if self.ramp_s < 0 or self.read_period_s <= 0 or self.neutral_settle_s < 0:
            raise ConfigError("ramp_s, neutral_settle_s must be >= 0 and read_period_s > 0")
        if self.rx_timeout_floor_ms is not None and not 0 < self.rx_timeout_floor_ms <= 5000:
            raise ConfigError("rx_timeout_floor_ms: must be in (0, 5000] ms, or null for the SDK default")
        if self.return_delay_time_us is not None and not 0 <= self.return_delay_time_us <= 508:
            raise ConfigError("return_delay_time_us: must be 0..508 (register 9, unit 2 us)")

    @property
    def mode_value(self) -> int:
        return xl330.MODE_BY_NAME[self.operating_mode]


@dataclass
class ForearmStatus:
    t_s: float
    position_deg: np.ndarray
    current_ma: np.ndarray
    temperature_c: np.ndarray
    hardware_error: list[int]


def latency_timer_path(port: str) -> Path | None:
    """sysfs latency_timer of a USB serial port (FTDI), or None for ptys and other ports."""
    tty = os.path.basename(os.path.realpath(port))
    path = SYSFS_USB_SERIAL / tty / "latency_timer"
    return path if path.exists() else None


def check_latency_timer(port: str, max_ms: int = 1) -> str | None:
    """A warning with the exact fix if the adapter's latency timer exceeds `max_ms`; None if fine/unknown."""
    path = latency_timer_path(port)
    if path is None:
        return None
    try:
        value = int(path.read_text().strip())
    except (OSError, ValueError):
        return None
    if value <= max_ms:
        return None
    return (
        f"forearm: USB latency timer of {port} is {value} ms (> {max_ms} ms): every servo reply can wait "
        f"that long. Fix: echo 1 | sudo tee {path}  (permanent: a udev rule "
        f'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{{latency_timer}}="1")'
    )


def _limit_pulse(angle_deg: float) -> int:
    return min(xl330.POSITION_MAX, max(0, xl330.deg_to_pulse(angle_deg)))


def open_port_handler(sdk, port: str | None, floor_ms: float | None, what: str):
    """Find the U2D2 (VID:PID) when `port` is None, open it with the SDK; errors name the port and the fix.

    Returns (port, PortHandler) at the SDK's default baud.
    """
    if port is None:
        from glovity.devices import usb

        port = usb.find_port([usb.FTDI], "forearm U2D2", hint="The forearm servos hang on a ROBOTIS U2D2 (FTDI)")
    ph = _port_handler(sdk, port, floor_ms)
    try:
        opened = ph.openPort()
    except Exception as exc:  # serial.SerialException and OSError
        raise DeviceNotFound(
            f"{what}: cannot open {port}: {exc}. Check the U2D2 cable, the path (--port) and "
            "that you are in the dialout group (sudo usermod -aG dialout $USER)"
        ) from exc
    if not opened:
        raise DeviceNotFound(f"{what}: cannot open {port}; check the path (--port) and permissions")
    return port, ph


def _port_handler(sdk, port: str, floor_ms: float | None):
    """The SDK's PortHandler, with a floor under its reply timeout when configured."""
    if floor_ms is None:
        return sdk.PortHandler(port)

    class _PatientPortHandler(sdk.PortHandler):
        def setPacketTimeout(self, packet_length):
            super().setPacketTimeout(packet_length)
            self.packet_timeout = max(self.packet_timeout, float(floor_ms))

        def setPacketTimeoutMillis(self, msec):
            super().setPacketTimeoutMillis(max(msec, float(floor_ms)))

    return _PatientPortHandler(port)


class Forearm:
    """The forearm device. No I/O until `connect()`; use as a context manager."""

    def __init__(
        self,
        config: ForearmConfig | None = None,
        calibration: calib.ForearmCalibration | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or ForearmConfig()
        self.config.validate()
        self._calibration = calibration
        self._clock = clock
        self._lock = threading.RLock()
        self._ph = None
        self._pk = None
        self._sdk = None
        self._gsw = None
        self._gsr_err = None
        self._gsr_status = None
        self.port: str | None = None
        self.connected = False
        self.torque_on = False
        self.warnings: list[str] = []
        ids = self.config.servo_ids
        self.min_deg = np.zeros(len(ids))
        self.max_deg = np.zeros(len(ids))
        self.neutral_deg = np.zeros(len(ids))
        self._cmd_deg: np.ndarray | None = None
        self._last_cmd_t: float | None = None
        self._ramp_t0: float | None = None
        self._ramp_from: np.ndarray | None = None
        self._last_status_t = -1e9
        self.last_status: ForearmStatus | None = None
        self.last_write_t: float | None = None
        self.sync_writes = 0
        self.status_read_failures = 0
        self._use_fast = self.config.fast_sync_read
        self._fast_failures = 0
        self.rejected_commands = 0

    # -- lifecycle ----------------------------------------------------------
    def __enter__(self) -> Forearm:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def calibration(self) -> calib.ForearmCalibration | None:
        return self._calibration

    def _where(self) -> str:
        return f"forearm on {self.port} at {self.config.baud} bps"

    def connect(self, enable_torque: bool = True) -> Forearm:
        """Open, check and configure the servos; with enable_torque=False they stay limp
        (calibration: the wearer moves them by hand and read_status() reports where)."""
        if self.connected:
            return self
        cfg = self.config
        import dynamixel_sdk as sdk

        self._sdk = sdk
        self.port, ph = open_port_handler(sdk, cfg.port, cfg.rx_timeout_floor_ms, "forearm")
        if not ph.setBaudRate(cfg.baud):
            ph.closePort()
            raise DeviceError(f"forearm: {self.port} refused baud {cfg.baud}")
        self._ph, self._pk = ph, sdk.PacketHandler(2.0)
        try:
            self._setup(enable_torque)
        except BaseException:
            self._release_quietly()
            self._ph.closePort()
            self._ph = None
            raise
        self.connected = True
        return self

    def _setup(self, enable_torque: bool = True) -> None:
        cfg, sdk = self.config, self._sdk
        ids = cfg.servo_ids
        for sid in ids:
            model, res, err = self._pk.ping(self._ph, sid)
            if res != sdk.COMM_SUCCESS:
                raise DeviceError(
                    f"{self._where()}: no reply from servo id {sid} ({self._pk.getTxRxResult(res)}). Check "
                    "that the servos are powered (the U2D2 does not power them), the daisy chain, and that "
                    f"id and baud match (this driver expects ids {ids} at {cfg.baud} bps; list what is on the bus with "
                    f"`glovity wrench setup-servo --scan --port {self.port}`, set a new servo up with "
                    "`glovity wrench setup-servo --id N`)"
                )
            if model != xl330.MODEL_NUMBER:
                raise DeviceError(
                    f"{self._where()}: servo id {sid} is model {model}, expected XL330-M288 "
                    f"(model {xl330.MODEL_NUMBER})"
                )
        # Refuse to start on a servo that is already in shutdown.
        for sid in ids:
            bits = self._read(sid, xl330.ADDR_HARDWARE_ERROR_STATUS, 1)
            if bits:
                raise self._hw_error(sid, bits, when="at connect")
        lt = check_latency_timer(self.port, cfg.max_latency_timer_ms)
        if lt:
            self.warnings.append(lt)
            log.warning(lt)
        # Calibration: per device, from storage unless injected.
        if self._calibration is None:
            dev = cfg.device_id or calib.device_id_for_port(self.port)
            self._calibration = calib.load(dev, ids)
        entries = self._calibration.for_ids(ids)
        self.min_deg = np.array([e.min_deg for e in entries])
        self.max_deg = np.array([e.max_deg for e in entries])
        self.neutral_deg = np.array([e.neutral_deg for e in entries])
        # Torque off: EEPROM items (mode, limits, return delay) are writable only then.
        for sid in ids:
            self._write(sid, xl330.ADDR_TORQUE_ENABLE, 1, 0)
        self.torque_on = False
        slow: list[tuple[int, int]] = []
        for k, sid in enumerate(ids):
            rdt = self._read(sid, xl330.ADDR_RETURN_DELAY_TIME, 1)
            if cfg.return_delay_time_us is not None:
                want = int(round(cfg.return_delay_time_us / xl330.RETURN_DELAY_UNIT_US))
                if rdt != want:
                    self._write(sid, xl330.ADDR_RETURN_DELAY_TIME, 1, want)
            elif rdt > 0:
                slow.append((sid, rdt))
            self._write(sid, xl330.ADDR_OPERATING_MODE, 1, cfg.mode_value)
            self._write(sid, xl330.ADDR_MIN_POSITION_LIMIT, 4, _limit_pulse(self.min_deg[k]))
            self._write(sid, xl330.ADDR_MAX_POSITION_LIMIT, 4, _limit_pulse(self.max_deg[k]))
            limit = self._read(sid, xl330.ADDR_CURRENT_LIMIT, 2)
            goal = int(round(cfg.goal_current_ma / cfg.current_unit_ma))
            if goal > limit:
                log.warning("%s: servo id %d Current Limit is %d; goal current capped to it", self._where(), sid, limit)
                goal = limit
            # written in every mode: Goal Current is what mode 5 presses with
            self._write(sid, xl330.ADDR_GOAL_CURRENT, 2, goal)
        if slow:
            msg = (
                f"{self._where()}: Return Delay Time of servo(s) "
                + ", ".join(f"id {sid} = {rdt * 2} us (register 9 = {rdt})" for sid, rdt in slow)
                + '; each status reply waits that long. Fix: set "return_delay_time_us": 0 in the forearm '
                "config (the driver then writes register 9 = 0 with torque off at connect)"
            )
            self.warnings.append(msg)
            log.warning(msg)
        # Group objects, built once.
        self._gsw = sdk.GroupSyncWrite(self._ph, self._pk, xl330.ADDR_GOAL_POSITION, 4)
        self._gsr_err = sdk.GroupSyncRead(self._ph, self._pk, xl330.ADDR_HARDWARE_ERROR_STATUS, 1)
        self._gsr_status = sdk.GroupSyncRead(self._ph, self._pk, _STATUS_START, _STATUS_LEN)
        for sid in ids:
            self._gsw.addParam(sid, [0, 0, 0, 0])
            self._gsr_err.addParam(sid)
            self._gsr_status.addParam(sid)
        status = None
        for _ in range(self.FAST_READ_FALLBACK_AFTER + 1):  # lets a missing Fast Sync Read fall back
            status = self.read_status(check=True)
            if status is not None:
                break
        if status is None:
            raise DeviceError(
                f"{self._where()}: the status sync read got no reply; check Status Return Level "
                "(register 68 must be >= 1)"
            )
        present = status.position_deg
        off_turn = [(sid, p) for sid, p in zip(ids, present) if not 0.0 <= p <= 360.0]
        if off_turn:
            sid, p = off_turn[0]
            raise DeviceError(
                f"{self._where()}: servo id {sid} reports {p:.1f} deg, outside one turn (0..360): its multi-turn "
                "count is offset (extended or current-based position mode). Ramping from there would turn it "
                "by whole revolutions; power-cycle the servos (or reboot them) so the count restarts, then retry"
            )
        if not enable_torque:
            return
        # Torque on holds the present position; the first command ramps from there.
        for sid in ids:
            self._write(sid, xl330.ADDR_TORQUE_ENABLE, 1, 1)
        self.torque_on = True
        self._cmd_deg = present.copy()
        self._last_cmd_t = self._clock()
        self._ramp_t0 = None
        self._send(self._cmd_deg)

    # -- bus helpers ----------------------------------------------------------
    def _check(self, sid: int, what: str, res: int, err: int) -> None:
        if res != self._sdk.COMM_SUCCESS:
            raise DeviceError(
                f"{self._where()}: {what} of servo id {sid} failed: {self._pk.getTxRxResult(res)}. "
                "Check wiring, power and baud"
            )
        if err & p2.ERR_ALERT:
            bits = self._read(sid, xl330.ADDR_HARDWARE_ERROR_STATUS, 1, check_alert=False)
            raise self._hw_error(sid, bits, when=what)
        if err:
            raise DeviceError(f"{self._where()}: {what} of servo id {sid} refused: {p2.error_text(err)}")

    def _read(self, sid: int, address: int, size: int, check_alert: bool = True) -> int:
        fn = {1: self._pk.read1ByteTxRx, 2: self._pk.read2ByteTxRx, 4: self._pk.read4ByteTxRx}[size]
        with self._lock:
            value, res, err = fn(self._ph, sid, address)
        if not check_alert:
            err &= ~p2.ERR_ALERT
        self._check(sid, f"read of address {address}", res, err)
        return value

    def _write(self, sid: int, address: int, size: int, value: int) -> None:
        fn = {1: self._pk.write1ByteTxRx, 2: self._pk.write2ByteTxRx, 4: self._pk.write4ByteTxRx}[size]
        with self._lock:
            res, err = fn(self._ph, sid, address, int(value) & ((1 << (8 * size)) - 1))
        self._check(sid, f"write of address {address}", res, err)

    def _hw_error(self, sid: int, bits: int, when: str) -> ForearmHardwareError:
        names = ", ".join(xl330.hardware_error_names(bits)) or "Alert bit without error bits"
        return ForearmHardwareError(
            f"{self._where()}: servo id {sid} hardware error ({when}): {names} (Hardware Error Status "
            f"0x{bits:02x}). Torque is off. Fix the cause (5 V supply, load, temperature), then power-cycle "
            "the servos (only a reboot or power cycle clears a shutdown) before starting again",
            sid,
            bits,
        )

    def _send(self, angles_deg: np.ndarray) -> None:
        gsw = self._gsw
        for sid, a in zip(self.config.servo_ids, angles_deg):
            v = xl330.deg_to_pulse(float(a)) & 0xFFFFFFFF
            gsw.changeParam(sid, [v & 0xFF, (v >> 8) & 0xFF, (v >> 16) & 0xFF, v >> 24])
        with self._lock:
            res = gsw.txPacket()
            self.last_write_t = self._clock()
        if res != self._sdk.COMM_SUCCESS:
            raise DeviceError(f"{self._where()}: sync write of goal positions failed: {self._pk.getTxRxResult(res)}")
        self.sync_writes += 1

    # -- commands -------------------------------------------------------------
    def clamp(self, angles_deg) -> np.ndarray:
        """Angles limited to each servo's calibrated [min_deg, max_deg]; NaN -> neutral."""
        a = np.asarray(angles_deg, dtype=float).reshape(-1)
        if a.shape != self.neutral_deg.shape:
            raise ValueError(f"forearm: expected {len(self.neutral_deg)} angles, got {a.shape[0]}")
        a = np.where(np.isfinite(a), a, self.neutral_deg)
        return np.clip(a, self.min_deg, self.max_deg)

    def restart_ramp(self) -> None:
        """The next command ramps (over ramp_s) from the present command, as the first one does."""
        with self._lock:
            self._ramp_t0 = None

    def set_angles_deg(self, angles_deg) -> np.ndarray:
        """Command four servo angles (deg) in one sync write; returns what was sent after clamp, ramp, slew."""
        self._require_torque()
        cfg = self.config
        target = self.clamp(angles_deg)
        with self._lock:
            now = self._clock()
            if self._ramp_t0 is None:
                self._ramp_t0 = now
                self._ramp_from = self._cmd_deg.copy()
            alpha = 1.0 if cfg.ramp_s <= 0 else min(1.0, (now - self._ramp_t0) / cfg.ramp_s)
            if alpha < 1.0:
                target = self._ramp_from + alpha * (target - self._ramp_from)
            dt = max(0.0, now - self._last_cmd_t)
            step = np.clip(target - self._cmd_deg, -cfg.slew_deg_per_s * dt, cfg.slew_deg_per_s * dt)
            cmd = self._cmd_deg + step
            self._send(cmd)
            self._cmd_deg = cmd
            self._last_cmd_t = now
            return cmd.copy()

    def go_neutral(self) -> np.ndarray:
        """Command neutral at once (the retreat position; no host slew), and re-arm the ramp."""
        self._require_torque()
        with self._lock:
            self._send(self.neutral_deg)
            self._cmd_deg = self.neutral_deg.copy()
            self._last_cmd_t = self._clock()
            self._ramp_t0 = None
            return self._cmd_deg.copy()

    @property
    def commanded_deg(self) -> np.ndarray | None:
        return None if self._cmd_deg is None else self._cmd_deg.copy()

    def _require_torque(self) -> None:
        if not self.connected or not self.torque_on:
            raise DeviceError(f"{self._where()}: not connected with torque on; call connect() first")

    # -- status ---------------------------------------------------------------
    FAST_READ_FALLBACK_AFTER = 3

    def _group_read(self, group) -> bool:
        """Fast sync read when enabled; after FAST_READ_FALLBACK_AFTER fast failures in a row that a
        plain sync read then answers, stay on plain sync read (firmware without 0x8A: UNCONFIRMED
        which XL330 firmware versions have it)."""
        ok = self._sdk.COMM_SUCCESS
        with self._lock:
            if self._use_fast:
                res = group.fastSyncRead()
                if res == ok:
                    self._fast_failures = 0
                    return True
                self._fast_failures += 1
                if self._fast_failures < self.FAST_READ_FALLBACK_AFTER:
                    self.status_read_failures += 1
                    log.debug("%s: fast sync read failed: %s", self._where(), self._pk.getTxRxResult(res))
                    return False
            res = group.txRxPacket()
            if res == ok and self._use_fast:
                self._use_fast = False
                msg = (
                    f"{self._where()}: Fast Sync Read (0x8A) failed {self._fast_failures} times in a row "
                    "but plain Sync Read works; using Sync Read from now on (set fast_sync_read: false "
                    "to skip the attempt)"
                )
                self.warnings.append(msg)
                log.warning(msg)
        if res != ok:
            self.status_read_failures += 1
            log.debug("%s: status read failed: %s", self._where(), self._pk.getTxRxResult(res))
            return False
        return True

    def read_status(self, check: bool = True) -> ForearmStatus | None:
        """Present position, current, temperature and hardware error of all servos (None if a reply was lost).

        A hardware error turns torque off on every servo and raises ForearmHardwareError.
        """
        ids = self.config.servo_ids
        with self._lock:
            self._last_status_t = self._clock()
            if not self._group_read(self._gsr_err):
                return None
            errs = [self._gsr_err.getData(i, xl330.ADDR_HARDWARE_ERROR_STATUS, 1) for i in ids]
            if check:
                for sid, bits in zip(ids, errs):
                    if bits:
                        self._torque_off_all()
                        raise self._hw_error(sid, bits, when="status read")
            if not self._group_read(self._gsr_status):
                return None
            g = self._gsr_status
            pos = [xl330.to_signed(g.getData(i, xl330.ADDR_PRESENT_POSITION, 4), 4) for i in ids]
            cur = [xl330.to_signed(g.getData(i, xl330.ADDR_PRESENT_CURRENT, 2), 2) for i in ids]
            temp = [g.getData(i, xl330.ADDR_PRESENT_TEMPERATURE, 1) for i in ids]
            st = ForearmStatus(
                self._clock(),
                np.array(pos, float) * xl330.DEG_PER_PULSE,
                np.array(cur, float) * self.config.current_unit_ma,
                np.array(temp, float),
                errs,
            )
            self.last_status = st
            return st

    def service(self) -> ForearmStatus | None:
        """Read status if read_period_s has passed (call between commands, never right before one)."""
        if self._clock() - self._last_status_t >= self.config.read_period_s:
            return self.read_status()
        return None

    def reboot(self, servo_id: int) -> None:
        """Reboot one servo (clears a hardware error; torque comes back off)."""
        with self._lock:
            res, err = self._pk.reboot(self._ph, servo_id)
        self._check(servo_id, "reboot", res, err & ~p2.ERR_ALERT)
        self.torque_on = False

    # -- shutdown ---------------------------------------------------------------
    def _torque_off_all(self) -> None:
        for sid in self.config.servo_ids:
            try:
                with self._lock:
                    self._pk.write1ByteTxRx(self._ph, sid, xl330.ADDR_TORQUE_ENABLE, 0)
            except Exception:  # pragma: no cover - best effort on the way out
                log.exception("forearm: torque off of servo %d failed", sid)
        self.torque_on = False

    def _release_quietly(self) -> None:
        if self._ph is not None and self._pk is not None:
            self._torque_off_all()

    def go_neutral_and_release(self) -> None:
        """Neutral, wait (up to neutral_settle_s) for the servos to get there, then torque off."""
        if not self.connected:
            return
        try:
            if self.torque_on:
                self.go_neutral()
                deadline = time.monotonic() + self.config.neutral_settle_s  # a real wait, whatever the clock
                while time.monotonic() < deadline:
                    st = self.read_status(check=False)
                    if st is not None and np.all(np.abs(st.position_deg - self.neutral_deg) < 2.0):
                        break
                    time.sleep(0.01)
        except Exception:
            log.exception("%s: going to neutral failed; turning torque off", self._where())
        finally:
            self._torque_off_all()

    def close(self) -> None:
        """Neutral, torque off, close the port. Safe to call twice."""
        if self._ph is None:
            return
        try:
            self.go_neutral_and_release()
        finally:
            with self._lock:
                try:
                    self._ph.closePort()
                except Exception:  # pragma: no cover
                    pass
                self._ph = None
                self.connected = False
