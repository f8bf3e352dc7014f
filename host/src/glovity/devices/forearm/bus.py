"""Forearm driver: four XL330 servos on dynamixel-sdk.

One GroupSyncWrite of all four goal positions per command; status (present
position, current, temperature, hardware error, Bus Watchdog) by (fast) sync
read at a lower rate. Safety: the host clamps every command to the calibrated
range and to a slew rate, ramps the first command from the present position,
writes the same range into the servos' own Min/Max Position Limit registers,
arms each servo's Bus Watchdog while torque is on (the hardware backstop when
the host dies), goes to neutral and turns torque off on close (also on errors
and Ctrl-C through the context manager) and checks both by reading the
registers back, and turns torque off and raises `ForearmHardwareError` (servo
id and error names) as soon as a servo reports a hardware error.

Fault model (glovity.devices.health): every dynamixel-sdk call is a transport
boundary. An OSError / SerialException / termios error (the port vanished) is
LOST at once; a missing or malformed reply (the SDK's RX timeout or corrupt
result, or any exception the SDK's parsing raises, e.g. IndexError on a short
status packet) is STALE, and `lost_after_failures` of them in a row are LOST.
While LOST nothing is written; the keeper thread reopens the same path every
`reconnect_interval_s` and re-initialises the servos (a power-cycled servo
comes back with torque off and its RAM at defaults), then the health is OK
again and the next command ramps from where the servos are.

Threads: the keeper thread is the forearm's own I/O thread. It reads status
every `read_period_s` (right after a command went out, so the read is over
before the next one comes), keeps the Bus Watchdog fed when no command goes
out, and reconnects. The caller's thread (the FT300 reader, for the wrench
path) only writes commands, and `set_angles_deg(..., wait_s=)` bounds how long
a command waits for the bus: a status read stuck on a silent or babbling bus
then costs the caller at most wait_s, never its own stream's freshness.

Note on limits: the XL330 enforces Min/Max Position Limit only in position mode
(3); in current-based position mode (5, the default) the registers are written
too but the servo does not apply them (devices.md 2.4), so the host clamp and
the goal-current cap are the guards there.
"""

from __future__ import annotations

import logging
import select
import termios
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from glovity.config import bounded, check_fields
from glovity.devices.forearm import calibration as calib
from glovity.devices.forearm import protocol2 as p2
from glovity.devices.forearm import xl330
from glovity.devices.health import Health, LinkState, exc_text
from glovity.errors import ConfigError, DeviceBusy, DeviceError, DeviceNotFound

log = logging.getLogger(__name__)

DEVICE = "forearm"
SDK_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)
_STATUS_START = xl330.ADDR_PRESENT_CURRENT  # 126 .. 146: current, velocity, position, ..., temperature
_STATUS_LEN = xl330.ADDR_PRESENT_TEMPERATURE + 1 - _STATUS_START  # 21 bytes
_ERR_START = xl330.ADDR_HARDWARE_ERROR_STATUS - 1  # 69 Registered Instruction, 70 Hardware Error Status
_ERR_LEN = 2
FIX_PORT = (
    "Check the U2D2's USB cable and the servos' 5 V supply; the driver reopens the same port by itself "
    "when it comes back (cut the servo supply to release the arm at once)"
)


def _transport_errors() -> tuple[type[BaseException], ...]:
    import serial

    return (OSError, termios.error, serial.SerialException)


# Tries of each confirming read of a safe state (the neutral goals' read-back; at stop the group status read
# and each register read-back). A reply missed on a loaded host is asked again; the confirmation is never
# skipped.
STOP_CONFIRM_TRIES = 3


class ForearmHardwareError(DeviceError):
    """A servo reported a hardware error (its torque is off; only a reboot or power cycle clears it)."""

    def __init__(self, message: str, servo_id: int, bits: int):
        super().__init__(message)
        self.servo_id = servo_id
        self.bits = bits
        self.names = xl330.hardware_error_names(bits)


class ForearmLinkError(DeviceError):
    """The bus failed: `lost` when the port itself failed (vanished, I/O error), else a reply was missing or
    malformed (no reply, bad CRC, a status packet the SDK could not parse)."""

    def __init__(self, message: str, lost: bool = False):
        super().__init__(message)
        self.lost = lost


class ForearmSafeError(DeviceError):
    """A safe action (neutral, torque off) did not take effect on `servo_ids`, as read back from them."""

    def __init__(self, message: str, servo_ids: list[int], readback: SafeReadback | None = None):
        super().__init__(message)
        self.servo_ids = servo_ids
        self.readback = readback


@dataclass
class ForearmConfig:
    port: str | None = None  # None: the U2D2 by `glovity ports --assign`, else by USB VID:PID
    baud: int = 1_000_000
    servo_ids: list[int] = field(default_factory=lambda: [1, 2, 3, 4])
    operating_mode: Literal["current_position", "position"] = "current_position"
    goal_current_ma: float = bounded(300.0, 1.0, xl330.CURRENT_LIMIT_MAX * 5.0, "mA")  # how hard a servo presses
    current_unit_ma: float = bounded(xl330.CURRENT_UNIT_MA, 0.5, 5.0, "mA")  # UNCONFIRMED (1 mA vs 2.69 mA)
    slew_deg_per_s: float = bounded(360.0, 1.0, 720.0, "deg/s")  # the XL330 turns at most ~620 deg/s
    ramp_s: float = bounded(1.0, 0.1, 10.0, "s")  # first move (and the move back after a fault)
    read_period_s: float = bounded(0.05, 0.01, 0.5, "s")  # status sync read period
    fast_sync_read: bool = True
    return_delay_time_us: int | None = bounded(None, 0, 508, "us")  # None: leave as is (warn if > 0)
    max_latency_timer_ms: int = bounded(1, 0, 255, "ms")
    neutral_settle_s: float = bounded(0.5, 0.0, 5.0, "s")  # how long close() waits for the servos at neutral
    neutral_tolerance_deg: float = bounded(3.0, 0.5, 20.0, "deg")  # "at neutral" when read back within this
    # Bus Watchdog (register 98, unit 20 ms): armed while torque is on. If no instruction packet reaches a
    # servo for this long (the host died, the U2D2 was unplugged) the servo stops by itself.
    bus_watchdog_ms: int = bounded(100, 40, 1000, "ms")
    lost_after_failures: int = bounded(3, 1, 20)  # missing/malformed status replies in a row => LOST
    reconnect: bool = True  # reopen the same port when the device comes back
    reconnect_interval_s: float = bounded(0.25, 0.05, 5.0, "s")
    device_id: str | None = None  # calibration key; None: USB serial number of the adapter
    # Floor of the SDK's reply timeout (ms). None keeps the SDK's own (about 34 ms: 2 x its
    # 16 ms LATENCY_TIMER + 2 ms + wire time); raise it on a loaded host or a slow adapter.
    rx_timeout_floor_ms: float | None = bounded(None, 1.0, 5000.0, "ms")
    # Host-death guardian (guardian.py): a separate process, started before torque goes on, that turns torque
    # off when this program dies without close() (SIGKILL included); the watchdog alone leaves them holding.
    guardian: bool = True
    guardian_timeout_s: float = bounded(2.0, 0.1, 30.0, "s")  # how long it keeps trying after the death

    def validate(self) -> None:
        check_fields(self)
        if isinstance(self.baud, bool) or self.baud not in xl330.BAUD_TO_CODE or self.baud not in SDK_BAUDS:
            raise ConfigError(
                f"baud: {self.baud} is not an XL330 baud rate "
                f"(valid: {', '.join(str(b) for b in sorted(xl330.BAUD_TO_CODE))})"
            )
        if len(self.servo_ids) != 4 or len(set(self.servo_ids)) != 4:
            raise ConfigError(f"servo_ids: need four distinct ids, got {self.servo_ids}")
        if not all(0 <= i <= p2.MAX_ID for i in self.servo_ids):
            raise ConfigError(f"servo_ids: ids must be 0..{p2.MAX_ID}, got {self.servo_ids}")
        top = xl330.CURRENT_LIMIT_MAX * self.current_unit_ma
        if not self.goal_current_ma <= top:
            raise ConfigError(f"goal_current_ma: {self.goal_current_ma:g} is out of range (allowed: 1..{top:g} mA)")
        if self.bus_watchdog_ms % xl330.BUS_WATCHDOG_UNIT_MS:
            raise ConfigError(
                f"bus_watchdog_ms: {self.bus_watchdog_ms} is not a multiple of {xl330.BUS_WATCHDOG_UNIT_MS} ms "
                "(the register's unit)"
            )
        if self.rx_timeout_floor_ms is not None and self.rx_timeout_floor_ms * 2 > self.bus_watchdog_ms:
            raise ConfigError(
                f"rx_timeout_floor_ms: {self.rx_timeout_floor_ms:g} ms is more than half of bus_watchdog_ms "
                f"({self.bus_watchdog_ms} ms): one lost reply would keep the bus silent long enough to trip the "
                f"servos' watchdog. Raise bus_watchdog_ms to {min_watchdog_ms(self.rx_timeout_floor_ms)} or lower "
                "the timeout"
            )
        if self.operating_mode not in ("current_position", "position"):
            raise ConfigError(f"operating_mode: must be 'current_position' or 'position', got {self.operating_mode!r}")

    @property
    def mode_value(self) -> int:
        return xl330.MODE_BY_NAME[self.operating_mode]

    @property
    def watchdog_units(self) -> int:
        return self.bus_watchdog_ms // xl330.BUS_WATCHDOG_UNIT_MS

    @property
    def keepalive_s(self) -> float:
        """Longest bus silence the driver allows while torque is on: a quarter of the watchdog time."""
        return max(0.005, self.bus_watchdog_ms / 4000.0)


def min_watchdog_ms(rx_timeout_floor_ms: float | None, default: int = 100) -> int:
    """The shortest Bus Watchdog that tolerates one missed reply at this reply timeout: twice the timeout,
    rounded up to the register's 20 ms unit, at least `default` (ConfigError beyond the 1000 ms bound)."""
    if rx_timeout_floor_ms is None:
        return default
    unit = xl330.BUS_WATCHDOG_UNIT_MS
    ms = max(default, int(-(-2 * rx_timeout_floor_ms // unit)) * unit)
    if ms > 1000:
        raise ConfigError(
            f"rx_timeout_floor_ms: {rx_timeout_floor_ms:g} ms needs a Bus Watchdog of {ms} ms (allowed: up to 1000 ms)"
        )
    return ms


@dataclass
class ForearmStatus:
    t_s: float
    position_deg: np.ndarray
    current_ma: np.ndarray
    temperature_c: np.ndarray
    hardware_error: list[int]
    bus_watchdog: list[int] = field(default_factory=list)  # register 98 per servo (-1: it fired)


@dataclass(frozen=True)
class ServoReadback:
    """One servo's safety registers as read back from it (None: no valid reply; `error` says why)."""

    servo_id: int
    neutral_deg: float
    tolerance_deg: float
    torque_enable: int | None = None
    present_deg: float | None = None
    goal_deg: float | None = None
    bus_watchdog: int | None = None
    error: str = ""

    @property
    def torque_off(self) -> bool | None:
        return None if self.torque_enable is None else self.torque_enable == 0

    @property
    def at_neutral(self) -> bool | None:
        if self.present_deg is None:
            return None
        return abs(self.present_deg - self.neutral_deg) <= self.tolerance_deg

    def describe(self) -> str:
        if self.torque_enable is None and self.present_deg is None:
            return f"servo {self.servo_id}: no reply ({self.error or 'unknown'})"
        torque = {None: "torque ?", True: "torque off", False: "TORQUE ON"}[self.torque_off]
        if self.present_deg is None:
            where = "position ?"
        else:
            where = f"at {self.present_deg:.1f} deg (neutral {self.neutral_deg:.1f}"
            where += ")" if self.at_neutral else f", NOT within {self.tolerance_deg:g} deg)"
        return f"servo {self.servo_id}: {torque}, {where}"

    def as_dict(self) -> dict:
        return {
            "servo_id": self.servo_id,
            "torque_enable": self.torque_enable,
            "present_deg": None if self.present_deg is None else round(self.present_deg, 3),
            "goal_deg": None if self.goal_deg is None else round(self.goal_deg, 3),
            "neutral_deg": round(self.neutral_deg, 3),
            "at_neutral": self.at_neutral,
            "bus_watchdog": self.bus_watchdog,
            "error": self.error,
        }


@dataclass(frozen=True)
class SafeReadback:
    """What the servos said about their safe state, read back register by register (`Forearm.read_back_safe`)."""

    port: str
    t_s: float
    servos: tuple[ServoReadback, ...]

    @property
    def torque_off(self) -> bool:
        return all(s.torque_off is True for s in self.servos)

    @property
    def at_neutral(self) -> bool:
        return all(s.at_neutral is True for s in self.servos)

    @property
    def safe(self) -> bool:
        """Every servo answered and has torque off (a limp servo cannot press; where it rests is reported
        by `at_neutral`, and a neutral that was commanded but not reached is an error of its own)."""
        return self.torque_off

    def problems(self) -> list[ServoReadback]:
        """Servos that did not confirm torque off."""
        return [s for s in self.servos if s.torque_off is not True]

    def summary(self) -> str:
        return f"forearm on {self.port} (read back): " + "; ".join(s.describe() for s in self.servos)

    def as_dict(self) -> dict:
        return {
            "port": self.port,
            "safe": self.safe,
            "torque_off": self.torque_off,
            "at_neutral": self.at_neutral,
            "servos": [s.as_dict() for s in self.servos],
        }


def open_port_handler(sdk, port: str | None, floor_ms: float | None, what: str):
    """Find the U2D2 when `port` is None (`glovity ports --assign`, else its USB VID:PID), open it
    exclusively with the SDK; errors name the port and the fix. A port held by another program raises
    DeviceBusy naming that program's PID.

    Returns (port, PortHandler) at the SDK's default baud.
    """
    if port is None:
        from glovity.devices import usb

        port = usb.resolve_port(
            "forearm", None, [usb.FTDI], "forearm U2D2", hint="The forearm servos hang on a ROBOTIS U2D2 (FTDI)"
        )
    ph = _port_handler(sdk, port, floor_ms, what)
    try:
        opened = ph.openPort()
    except DeviceBusy:
        raise
    except Exception as exc:  # serial.SerialException and OSError
        raise DeviceNotFound(
            f"{what}: cannot open {port}: {exc}. Check the U2D2 cable, the path (--port) and "
            "that you are in the dialout group (sudo usermod -aG dialout $USER)"
        ) from exc
    if not opened:
        raise DeviceNotFound(f"{what}: cannot open {port}; check the path (--port) and permissions")
    return port, ph


def _port_handler(sdk, port: str, floor_ms: float | None, what: str = "forearm (U2D2)"):
    """The SDK's PortHandler, opened exclusively, with a floor under its reply timeout when configured,
    counting the stray bytes the SDK throws away before each transmit."""
    from glovity.devices.ports import exclusive_port_handler_class

    base = exclusive_port_handler_class(sdk, what)

    class _ForearmPortHandler(base):
        stray_bytes = 0  # bytes that were waiting when a new request went out (late replies, line noise)

        def clearPort(self):  # noqa: N802 (the SDK's name)
            try:
                self.stray_bytes += self.ser.in_waiting
            except Exception:  # counting is best effort; the reset below reports a dead port
                pass
            super().clearPort()

        def readPort(self, length):  # noqa: N802
            # The SDK polls this in a tight loop until its reply is complete; when nothing has arrived
            # yet, wait for the next byte in select() instead (it wakes as soon as one arrives), so the
            # loop neither burns a core nor holds the GIL away from the other threads of the program.
            data = self.ser.read(length)
            if not data:
                try:
                    select.select([self.ser.fileno()], [], [], 0.001)
                except (OSError, ValueError, AttributeError):
                    pass  # no file descriptor (or it just closed): the next read reports it
            return data

        def setPacketTimeout(self, packet_length):  # noqa: N802
            super().setPacketTimeout(packet_length)
            if floor_ms is not None:
                self.packet_timeout = max(self.packet_timeout, float(floor_ms))

        def setPacketTimeoutMillis(self, msec):  # noqa: N802
            super().setPacketTimeoutMillis(msec if floor_ms is None else max(msec, float(floor_ms)))

    return _ForearmPortHandler(port)


PKT_ID, PKT_INSTRUCTION, PKT_PARAMETER0 = 4, 7, 8  # offsets in a Protocol 2.0 packet (robotis_def)


def _status_data(sdk, rxpacket, dxl_id: int, size: int):
    """The data of a status packet that answers a read of `size` bytes from `dxl_id`, or None.

    dynamixel-sdk slices `size` bytes after the error byte whatever the packet's length, so a short
    status would hand over its CRC (or raise IndexError); the length is checked here."""
    if len(rxpacket) != size + 11 or rxpacket[PKT_ID] != dxl_id or rxpacket[PKT_INSTRUCTION] != 0x55:
        return None
    return bytearray(rxpacket[PKT_PARAMETER0 + 1 : PKT_PARAMETER0 + 1 + size])


def _strict_group_sync_read(sdk):
    """GroupSyncRead whose replies must answer the request exactly: one status per id, in request order,
    with exactly `data_length` bytes (plain 0x82), or one combined packet of the right length whose blocks
    carry the requested ids in order (fast 0x8A). The SDK's own packet reception (rxPacket: header search,
    CRC) is kept; what it would accept but does not check fails with COMM_RX_CORRUPT:
    - its readRx skips packets of other ids while it waits, so data from two replies could be paired;
    - its fast sync read slices fixed-size blocks from any packet with a good CRC (IndexError on a short
      one), and keeps the previous data of an id a malformed reply left out."""

    class StrictGroupSyncRead(sdk.GroupSyncRead):
        def rxPacket(self):  # noqa: N802 (the SDK's name)
            self.last_result = False
            if not self.data_dict:
                return sdk.COMM_NOT_AVAILABLE
            for dxl_id in self.data_dict:
                rxpacket, result = self.ph.rxPacket(self.port, False)
                if result != sdk.COMM_SUCCESS:
                    return result
                data = _status_data(sdk, rxpacket, dxl_id, self.data_length)
                if data is None:
                    return sdk.COMM_RX_CORRUPT
                self.data_dict[dxl_id] = data
            self.last_result = True
            return sdk.COMM_SUCCESS

        def fastSyncReadRxPacket(self):  # noqa: N802
            self.last_result = False
            if not self.data_dict:
                return sdk.COMM_NOT_AVAILABLE
            ids = list(self.data_dict)
            step = self.data_length + 4  # ERR, ID, data, CRC
            rxpacket, result = self.ph.rxPacket(self.port, True)
            if result != sdk.COMM_SUCCESS:
                return result
            if len(rxpacket) != PKT_PARAMETER0 + step * len(ids) or rxpacket[PKT_ID] != sdk.BROADCAST_ID:
                return sdk.COMM_RX_CORRUPT
            got = {}
            for k, dxl_id in enumerate(ids):
                i = PKT_PARAMETER0 + k * step
                if rxpacket[i + 1] != dxl_id:
                    return sdk.COMM_RX_CORRUPT
                got[dxl_id] = bytearray(rxpacket[i + 2 : i + 2 + self.data_length])
            self.data_dict.update(got)
            self.last_result = True
            return sdk.COMM_SUCCESS

    return StrictGroupSyncRead


def _limit_pulse(angle_deg: float) -> int:
    return max(0, min(xl330.POSITION_MAX, xl330.deg_to_pulse(angle_deg)))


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
        self._gsr_wd = None
        self._gsr_goal = None
        self._gsr_status = None
        self.port: str | None = self.config.port
        self.health = Health(DEVICE, self.port or "")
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
        self.last_readback: SafeReadback | None = None
        self.safe_error: ForearmSafeError | None = None  # the last failed safe action (close() keeps it)
        self.hardware_fault: ForearmHardwareError | None = None
        self._use_fast = self.config.fast_sync_read
        self._fast_failures = 0
        self._failures_in_row = 0
        self._want_torque = False  # torque was on when the link went down: re-enable it on recovery
        self._last_tx_mono = 0.0
        self._keeper: threading.Thread | None = None
        self._stop = threading.Event()
        self._tx_event = threading.Event()  # a command went out: the keeper's cue for a due status read
        self._next_reconnect = 0.0
        self._last_reconnect_error = ""
        self._guardian = None  # guardian.Guardian while torque may be on
        self._guardian_checked = 0.0
        self._stats_lock = threading.Lock()
        self._stats = {
            "sync_writes": 0,
            "status_reads": 0,
            "status_read_failures": 0,
            "malformed_replies": 0,
            "watchdog_fires": 0,
            "reconnect_attempts": 0,
            "keepalives": 0,
            "busy_skips": 0,
        }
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

    @property
    def sync_writes(self) -> int:
        return self._stats["sync_writes"]

    @property
    def status_read_failures(self) -> int:
        return self._stats["status_read_failures"]

    def stats(self) -> dict:
        """Counters (a snapshot), the health and the bytes the SDK discarded."""
        with self._stats_lock:
            out = dict(self._stats)
        ph = self._ph
        out["stray_bytes"] = getattr(ph, "stray_bytes", 0) if ph is not None else 0
        out["health"] = self.health.snapshot().as_dict()
        return out

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    def _where(self) -> str:
        return f"forearm on {self.port} at {self.config.baud} bps"

    def connect(self, enable_torque: bool = True) -> Forearm:
        """Open, check and configure the servos; with enable_torque=False they stay limp
        (calibration: the wearer moves them by hand and read_status() reports where)."""
        if self.connected:
            return self
        self._open()
        try:
            self._setup(enable_torque)
        except BaseException:
            self._release_quietly()
            self._dismiss_guardian()
            self._close_port()
            raise
        self.connected = True
        self.health.ok()
        if enable_torque:
            self._stop.clear()
            self._keeper = threading.Thread(target=self._keeper_loop, name="forearm-keeper", daemon=True)
            self._keeper.start()
        return self

    def _open(self) -> None:
        import dynamixel_sdk as sdk

        cfg = self.config
        self._sdk = sdk
        self.port, ph = open_port_handler(sdk, self.port, cfg.rx_timeout_floor_ms, "forearm")
        self.health.set_port(self.port)
        if not ph.setBaudRate(cfg.baud):
            ph.closePort()
            raise DeviceError(f"forearm: {self.port} refused baud {cfg.baud}")
        self.attach(ph, sdk.PacketHandler(2.0), sdk)

    def attach(self, port_handler, packet_handler, sdk=None) -> None:
        """Use an already open SDK port handler (connect() calls this; the fuzz bench passes one that
        replays bytes). Builds the group read/write objects."""
        if sdk is None:
            import dynamixel_sdk as sdk
        self._sdk = sdk
        ids = self.config.servo_ids
        with self._lock:
            self._ph, self._pk = port_handler, packet_handler
            self._gsw = sdk.GroupSyncWrite(self._ph, self._pk, xl330.ADDR_GOAL_POSITION, 4)
            group = _strict_group_sync_read(sdk)
            # Each read of a status cycle has its own reply length (2, 1, 21 bytes; goals 4): Protocol 2.0
            # replies carry no request number, so a reply that comes late (after its read timed out)
            # would otherwise pass for the answer to the next read of the same size.
            self._gsr_err = group(self._ph, self._pk, _ERR_START, _ERR_LEN)
            self._gsr_wd = group(self._ph, self._pk, xl330.ADDR_BUS_WATCHDOG, 1)
            self._gsr_goal = group(self._ph, self._pk, xl330.ADDR_GOAL_POSITION, 4)
            self._gsr_status = group(self._ph, self._pk, _STATUS_START, _STATUS_LEN)
            for sid in ids:
                self._gsw.addParam(sid, [0, 0, 0, 0])
                for g in (self._gsr_err, self._gsr_wd, self._gsr_goal, self._gsr_status):
                    g.addParam(sid)

    def _setup(self, enable_torque: bool = True) -> None:
        cfg = self.config
        ids = cfg.servo_ids
        for sid in ids:
            model, res, _err = self._io("ping", self._pk.ping, self._ph, sid)
            if res != self._sdk.COMM_SUCCESS:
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
        from glovity.devices.usb import check_latency_timer

        lt = check_latency_timer(self.port, cfg.max_latency_timer_ms, "forearm", "every servo reply can wait that long")
        if lt and lt not in self.warnings:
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
        # A previous program may have left a fired watchdog (goals read-only until 98 = 0): clear it.
        for sid in ids:
            self._write(sid, xl330.ADDR_BUS_WATCHDOG, 1, 0)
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
            if msg not in self.warnings:
                self.warnings.append(msg)
                log.warning(msg)
        status = None
        for _ in range(self.FAST_READ_FALLBACK_AFTER + 1):  # lets a missing Fast Sync Read fall back
            status = self._read_status_once(check=True)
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
        self._failures_in_row = 0
        if not enable_torque:
            return
        # The guardian first, so that no moment with torque on is left without it.
        self._start_guardian()
        # Torque on holds the present position; the first command ramps from there.
        for sid in ids:
            self._write(sid, xl330.ADDR_TORQUE_ENABLE, 1, 1)
        self.torque_on = True
        self._want_torque = True
        self._arm_watchdog()
        self._cmd_deg = present.copy()
        self._last_cmd_t = self._clock()
        self._ramp_t0 = None
        self._send(self._cmd_deg)

    # -- host-death guardian ---------------------------------------------------
    @property
    def guardian_pid(self) -> int | None:
        """PID of the guardian process while it runs (None: off, or not started)."""
        g = self._guardian
        return g.pid if g is not None and g.alive else None

    def _start_guardian(self) -> None:
        cfg = self.config
        if not cfg.guardian or (self._guardian is not None and self._guardian.alive):
            return
        from glovity.devices.forearm.guardian import Guardian

        g = Guardian(self.port, cfg.baud, cfg.servo_ids, cfg.guardian_timeout_s, cfg.rx_timeout_floor_ms)
        try:
            pid = g.start()
        except OSError as exc:
            raise DeviceError(
                f"{self._where()}: could not start the host-death guardian ({exc}); torque stays off. Without it "
                "the servos would keep pressing if this program died. Fix the cause, or set guardian: false in "
                "the forearm config to run on the Bus Watchdog alone"
            ) from exc
        self._guardian = g
        self._guardian_checked = time.monotonic()
        log.debug("%s: host-death guardian started (PID %d)", self._where(), pid)

    def _check_guardian(self) -> None:
        """Keeper: a guardian that died (someone killed it) is restarted while torque is on, and said once."""
        g = self._guardian
        now = time.monotonic()
        if g is None or now - self._guardian_checked < 0.5:
            return
        self._guardian_checked = now
        if g.alive or not self.torque_on:
            return
        log.warning(
            "%s: the host-death guardian (PID %s) exited (code %s) while torque is on; starting a new one",
            self._where(),
            g.pid,
            g.returncode,
        )
        self._guardian = None
        try:
            with self._lock:
                self._start_guardian()
        except DeviceError as exc:
            self.health.fault(str(exc))

    def _dismiss_guardian(self) -> None:
        """Clean close: tell the guardian to exit without touching the bus (while we still hold the port)."""
        g, self._guardian = self._guardian, None
        if g is not None:
            code = g.dismiss()
            if code not in (0, None):
                log.warning("%s: the host-death guardian exited with code %s", self._where(), code)

    def _arm_watchdog(self) -> None:
        """Bus Watchdog on every servo, checked by reading it back (a servo that does not arm is an error)."""
        units = self.config.watchdog_units
        bad = []
        for sid in self.config.servo_ids:
            self._write(sid, xl330.ADDR_BUS_WATCHDOG, 1, units)
            got = xl330.to_signed(self._read(sid, xl330.ADDR_BUS_WATCHDOG, 1), 1)
            if got != units:
                bad.append((sid, got))
        if bad:
            raise ForearmSafeError(
                f"{self._where()}: the Bus Watchdog did not arm on "
                + ", ".join(f"servo id {sid} (register 98 reads {v}, wrote {units})" for sid, v in bad)
                + "; without it the servos keep pressing if this program dies. Check the servo firmware "
                "(Dynamixel Wizard) before using the device",
                [sid for sid, _ in bad],
            )

    # -- bus helpers ----------------------------------------------------------
    def _io(self, what: str, fn, *args):
        """One dynamixel-sdk call under the bus lock. Any exception it raises is a transport error of this
        bus (ForearmLinkError), never a crash of the caller: the SDK's parsing raises IndexError on some
        malformed packets, pyserial raises SerialException/OSError when the port vanishes."""
        with self._lock:
            ph = self._ph
            if ph is None:
                raise ForearmLinkError(f"forearm on {self.port}: {what}: the port is closed. {FIX_PORT}", lost=True)
            try:
                out = fn(*args)
            except _transport_errors() as exc:
                ph.is_using = False  # the SDK sets it per packet; an exception leaves it set
                raise self._link_error(what, exc_text(exc), lost=True) from exc
            except Exception as exc:
                ph.is_using = False
                self._count("malformed_replies")
                raise self._link_error(what, f"malformed reply ({type(exc).__name__}: {exc})") from exc
            self._last_tx_mono = time.monotonic()
            return out

    def _link_error(self, what: str, why: str, lost: bool = False) -> ForearmLinkError:
        if lost:
            msg = f"forearm on {self.port}: {what} failed: {why}: the port is gone or unusable. {FIX_PORT}"
        else:
            msg = (
                f"forearm on {self.port}: {what}: {why}. Check the servos' 5 V supply and the daisy chain "
                "(a loaded host can also delay replies: see rx_timeout_floor_ms)"
            )
        return ForearmLinkError(msg, lost=lost)

    def _check(self, sid: int, what: str, res: int, err: int) -> None:
        if res != self._sdk.COMM_SUCCESS:
            raise self._link_error(f"{what} of servo id {sid}", self._pk.getTxRxResult(res))
        if err & p2.ERR_ALERT:
            bits = self._read(sid, xl330.ADDR_HARDWARE_ERROR_STATUS, 1, check_alert=False)
            raise self._hw_error(sid, bits, when=what)
        if err:
            raise DeviceError(f"{self._where()}: {what} of servo id {sid} refused: {p2.error_text(err)}")

    def _read(self, sid: int, address: int, size: int, check_alert: bool = True, retries: int = 1) -> int:
        """One register read, tried again once when the reply is missing or malformed; the reply's length
        is checked here (the SDK's read4ByteTxRx raises IndexError on a short status packet)."""
        for attempt in range(retries + 1):
            try:
                return self._read_once(sid, address, size, check_alert)
            except ForearmLinkError as exc:
                if exc.lost or attempt == retries:
                    raise
                log.debug("%s: %s; trying again", self._where(), exc)
        raise AssertionError("unreachable")

    def _read_once(self, sid: int, address: int, size: int, check_alert: bool) -> int:
        """readTx + the SDK's rxPacket, then the reply is checked against the request (its id and its
        length: the SDK's readTxRx would take a short status packet's CRC as data)."""
        what = f"read of address {address}"

        def transact():
            res = self._pk.readTx(self._ph, sid, address, size)
            if res != self._sdk.COMM_SUCCESS:
                return None, res, 0
            while True:  # a status of another id (a late reply) is skipped, as the SDK does
                rxpacket, res = self._pk.rxPacket(self._ph, False)
                if res != self._sdk.COMM_SUCCESS or len(rxpacket) <= PKT_ID or rxpacket[PKT_ID] == sid:
                    break
            if res != self._sdk.COMM_SUCCESS:
                return None, res, 0
            return _status_data(self._sdk, rxpacket, sid, size), res, rxpacket[PKT_PARAMETER0]

        data, res, err = self._io(what, transact)
        if not check_alert:
            err &= ~p2.ERR_ALERT
        if res == self._sdk.COMM_SUCCESS and data is None:
            self._count("malformed_replies")
            raise self._link_error(f"{what} of servo id {sid}", "a status packet that does not answer the read")
        self._check(sid, what, res, err)
        return int.from_bytes(bytes(data), "little")

    def _write(self, sid: int, address: int, size: int, value: int, check_alert: bool = True, retries: int = 1) -> None:
        """One register write (idempotent), tried again once when the status reply is missing or malformed."""
        for attempt in range(retries + 1):
            try:
                return self._write_once(sid, address, size, value, check_alert)
            except ForearmLinkError as exc:
                if exc.lost or attempt == retries:
                    raise
                log.debug("%s: %s; trying again", self._where(), exc)

    def _write_once(self, sid: int, address: int, size: int, value: int, check_alert: bool) -> None:
        fn = {1: self._pk.write1ByteTxRx, 2: self._pk.write2ByteTxRx, 4: self._pk.write4ByteTxRx}[size]
        res, err = self._io(
            f"write of address {address}", fn, self._ph, sid, address, int(value) & ((1 << (8 * size)) - 1)
        )
        if not check_alert:
            err &= ~p2.ERR_ALERT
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
            res = self._io("sync write of goal positions", gsw.txPacket)
            self.last_write_t = self._clock()
        if res != self._sdk.COMM_SUCCESS:
            raise self._link_error("sync write of goal positions", self._pk.getTxRxResult(res), lost=True)
        self._count("sync_writes")

    # -- the fault model ------------------------------------------------------
    def _note_failure(self, exc: DeviceError) -> None:
        """Move the health for a failed transaction: the port failing is LOST at once; missing or malformed
        replies are STALE, and lost_after_failures of them in a row are LOST."""
        if isinstance(exc, ForearmLinkError) and exc.lost:
            self._go_lost(str(exc))
            return
        self._failures_in_row += 1
        if self._failures_in_row >= self.config.lost_after_failures:
            self._go_lost(
                f"{exc} ({self._failures_in_row} status reads in a row failed; reconnecting every "
                f"{self.config.reconnect_interval_s:g} s)"
            )
        else:
            self.health.stale(str(exc))

    def _note_ok(self) -> None:
        self._failures_in_row = 0
        if self.health.state is LinkState.STALE:
            self.health.ok()

    def _go_lost(self, message: str) -> None:
        with self._lock:
            was_up = self.connected
            self.connected = False
            self._want_torque = self._want_torque or self.torque_on
            self._close_port()
            self._next_reconnect = time.monotonic() + self.config.reconnect_interval_s
        if self.health.lost(message) or was_up:
            log.error("%s", message)

    @property
    def link_up(self) -> bool:
        return self.connected and self.health.state in (LinkState.OK, LinkState.STALE)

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

    def set_angles_deg(self, angles_deg, wait_s: float | None = None) -> np.ndarray | None:
        """Command four servo angles (deg) in one sync write; returns what was sent after clamp, ramp, slew.

        wait_s bounds the wait for the bus (a status read in progress): None waits as long as it takes; on
        a timeout nothing is sent, `busy_skips` counts it and None is returned (the caller's next command
        supersedes this one)."""
        self._require_torque()
        target = self.clamp(angles_deg)
        if wait_s is None:
            self._lock.acquire()
        elif not self._lock.acquire(timeout=wait_s):
            self._count("busy_skips")
            return None
        try:
            return self._set_locked(target)
        finally:
            self._lock.release()

    def _set_locked(self, target: np.ndarray) -> np.ndarray:
        """set_angles_deg with the bus lock held."""
        cfg = self.config
        self._require_torque()
        now = self._clock()
        if self._ramp_t0 is None:
            self._ramp_t0 = now
            self._ramp_from = self._cmd_deg.copy()
        alpha = min(1.0, (now - self._ramp_t0) / cfg.ramp_s)
        if alpha < 1.0:
            target = self._ramp_from + alpha * (target - self._ramp_from)
        dt = max(0.0, now - self._last_cmd_t)
        step = np.clip(target - self._cmd_deg, -cfg.slew_deg_per_s * dt, cfg.slew_deg_per_s * dt)
        cmd = self._cmd_deg + step
        try:
            self._send(cmd)
        except ForearmLinkError as exc:
            self._note_failure(exc)
            raise
        self._cmd_deg = cmd
        self._last_cmd_t = now
        self._tx_event.set()
        return cmd.copy()

    def go_neutral(self, verify: bool = False) -> np.ndarray:
        """Command neutral at once (the retreat position; no host slew), and re-arm the ramp.

        With verify=True the Goal Position registers are read back: a servo that did not take the
        neutral goal (e.g. its Bus Watchdog fired, which makes goals read-only) raises ForearmSafeError
        naming it; no reply raises ForearmLinkError."""
        self._require_torque()
        with self._lock:
            self._require_torque()
            try:
                self._send(self.neutral_deg)
            except ForearmLinkError as exc:
                self._note_failure(exc)
                raise
            self._cmd_deg = self.neutral_deg.copy()
            self._last_cmd_t = self._clock()
            self._ramp_t0 = None
            if verify:
                self._verify_goals(self.neutral_deg)
            return self._cmd_deg.copy()

    def _clear_fired_watchdogs(self) -> list[int]:
        """Clear the Bus Watchdog of every servo where it fired (98 reads -1: goals are read-only until it is
        cleared); returns their ids. Re-armed when torque is on. Raises ForearmLinkError when it cannot tell."""
        ids = self.config.servo_ids
        with self._lock:
            if not self._group_read(self._gsr_wd, 1):
                raise self._link_error("read of the Bus Watchdog registers", "no valid reply")
            fired = [
                sid
                for sid in ids
                if xl330.to_signed(self._gsr_wd.getData(sid, xl330.ADDR_BUS_WATCHDOG, 1), 1) == xl330.BUS_WATCHDOG_ERROR
            ]
            for sid in fired:
                self._write(sid, xl330.ADDR_BUS_WATCHDOG, 1, 0, check_alert=False)
            if fired:
                self._count("watchdog_fires")
                log.warning(
                    "%s: the Bus Watchdog had fired on servo id(s) %s (their goals were read-only); cleared",
                    self._where(),
                    ", ".join(map(str, fired)),
                )
                if self.torque_on:
                    self._arm_watchdog()
            return fired

    def _verify_goals(self, expected_deg: np.ndarray, retry_after_watchdog: bool = True) -> None:
        ids = self.config.servo_ids
        # the read-back is asked again when a reply is missed (a loaded host): the neutral goal is written
        # once; only an answer confirms it, and no answer after STOP_CONFIRM_TRIES is a failure
        for attempt in range(STOP_CONFIRM_TRIES):
            try:
                if self._group_read(self._gsr_goal, 4):
                    break
                if attempt == STOP_CONFIRM_TRIES - 1:
                    raise self._link_error("read-back of the goal positions", "no valid reply")
            except ForearmLinkError as exc:
                if exc.lost or attempt == STOP_CONFIRM_TRIES - 1:
                    self._note_failure(exc)
                    raise
        self._note_ok()
        goals = [
            xl330.to_signed(self._gsr_goal.getData(i, xl330.ADDR_GOAL_POSITION, 4), 4) * xl330.DEG_PER_PULSE
            for i in ids
        ]
        bad = [(sid, g, e) for sid, g, e in zip(ids, goals, expected_deg) if abs(g - e) > 2 * xl330.DEG_PER_PULSE]
        if bad and retry_after_watchdog:
            # A fired Bus Watchdog (the host stalled longer than bus_watchdog_ms) makes the goals read-only: clear
            # it and send the goal once more before calling it a failure (test_wrench_run_process under load:
            # "Goal Position reads 175.8 deg, commanded 180.0" at stop, the watchdog cleared only afterwards)
            try:
                fired = self._clear_fired_watchdogs()
            except ForearmLinkError:
                fired = []
            if fired:
                self._send(expected_deg)
                self._verify_goals(expected_deg, retry_after_watchdog=False)
                return
        if bad:
            err = ForearmSafeError(
                f"{self._where()}: going to neutral failed on "
                + ", ".join(f"servo id {sid} (Goal Position reads {g:.1f} deg, commanded {e:.1f})" for sid, g, e in bad)
                + ". Check that servo (a fired Bus Watchdog makes goals read-only until it is cleared)",
                [sid for sid, _, _ in bad],
            )
            self.safe_error = err
            self.health.fault(str(err))
            raise err

    @property
    def commanded_deg(self) -> np.ndarray | None:
        return None if self._cmd_deg is None else self._cmd_deg.copy()

    def _require_torque(self) -> None:
        if self.hardware_fault is not None:
            raise self.hardware_fault
        if not self.connected:
            if self.health.state is LinkState.LOST:
                raise ForearmLinkError(self.health.snapshot().message or f"forearm on {self.port}: lost", lost=True)
            raise DeviceError(f"{self._where()}: not connected; call connect() first")
        if not self.torque_on:
            raise DeviceError(f"{self._where()}: torque is off; call connect() first")

    # -- status ---------------------------------------------------------------
    FAST_READ_FALLBACK_AFTER = 3

    def _group_read(self, group, size: int) -> bool:
        """Fast sync read when enabled; after FAST_READ_FALLBACK_AFTER fast failures in a row that a
        plain sync read then answers, stay on plain sync read (firmware without 0x8A: UNCONFIRMED
        which XL330 firmware versions have it). Every servo's data must come back whole and from this
        reply: the SDK keeps the previous data of an id a malformed reply left out."""
        ok = self._sdk.COMM_SUCCESS
        ids = self.config.servo_ids
        with self._lock:
            for sid in ids:
                group.data_dict[sid] = bytearray()  # so a stale value cannot pass as fresh
            if self._use_fast:
                res = self._io("fast sync read", group.fastSyncRead)
                if res == ok:
                    self._fast_failures = 0
                    return self._whole(group, size)
                self._fast_failures += 1
                if self._fast_failures < self.FAST_READ_FALLBACK_AFTER:
                    log.debug("%s: fast sync read failed: %s", self._where(), self._pk.getTxRxResult(res))
                    return False
            res = self._io("sync read", group.txRxPacket)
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
            log.debug("%s: status read failed: %s", self._where(), self._pk.getTxRxResult(res))
            return False
        return self._whole(group, size)

    def _whole(self, group, size: int) -> bool:
        if all(len(group.data_dict.get(sid, b"")) == size for sid in self.config.servo_ids):
            return True
        self._count("malformed_replies")
        return False

    def read_status(self, check: bool = True) -> ForearmStatus | None:
        """Present position, current, temperature, hardware error and Bus Watchdog of all servos (None if a
        reply was lost or malformed: counted, and the health goes STALE, then LOST).

        A hardware error turns torque off on every servo and raises ForearmHardwareError. A fired Bus
        Watchdog (the host did not talk to the servos for bus_watchdog_ms) is reported as a FAULT, cleared
        and re-armed; the next command ramps from where the servos stopped."""
        try:
            st = self._read_status_once(check)
        except ForearmLinkError as exc:
            self._count("status_read_failures")
            self._note_failure(exc)
            return None
        if st is None:
            self._count("status_read_failures")
            self._note_failure(self._link_error("status read", "no valid reply from every servo"))
            return None
        self._note_ok()
        if check and any(v == xl330.BUS_WATCHDOG_ERROR for v in st.bus_watchdog):
            ids = self.config.servo_ids
            # Confirmed servo by servo and recovered in one hold of the bus lock: a neutral on another thread
            # may have cleared and re-armed it since this status was read (`_clear_fired_watchdogs`); acting on
            # the stale status then disarmed it again and sent the servos back to the positions in `st`
            # (test_neutral_after_a_fired_bus_watchdog... read the register as 0 under make test's load)
            with self._lock:
                try:
                    fired = [
                        sid
                        for sid, v in zip(ids, st.bus_watchdog)
                        if v == xl330.BUS_WATCHDOG_ERROR
                        and xl330.to_signed(self._read(sid, xl330.ADDR_BUS_WATCHDOG, 1, check_alert=False), 1)
                        == xl330.BUS_WATCHDOG_ERROR
                    ]
                except ForearmLinkError as exc:
                    self._note_failure(exc)
                    return st
                if fired:
                    self._recover_from_watchdog(st, fired)
        return st

    def _read_status_once(self, check: bool) -> ForearmStatus | None:
        ids = self.config.servo_ids
        with self._lock:
            self._last_status_t = self._clock()
            self._count("status_reads")
            if not self._group_read(self._gsr_err, _ERR_LEN):
                return None
            errs = [self._gsr_err.getData(i, xl330.ADDR_HARDWARE_ERROR_STATUS, 1) for i in ids]
            if check:
                for sid, bits in zip(ids, errs):
                    if bits:
                        # acting on it turns every servo off for good: ask that servo once more, alone
                        confirmed = self._read(sid, xl330.ADDR_HARDWARE_ERROR_STATUS, 1, check_alert=False)
                        if not confirmed:
                            self._count("malformed_replies")
                            log.warning(
                                "%s: a status read said servo id %d has hardware error 0x%02x, but it reads 0 "
                                "when asked again; ignored (a late or foreign reply)",
                                self._where(),
                                sid,
                                bits,
                            )
                            return None
                        bits = confirmed
                        err = self._hw_error(sid, bits, when="status read")
                        failed = self._torque_off_all()  # before anyone is told: readers check torque
                        if failed:
                            err = ForearmHardwareError(
                                f"{err} Torque off could not be confirmed on servo id(s) "
                                f"{', '.join(str(s) for s, _ in failed)}: cut the servos' supply",
                                sid,
                                bits,
                            )
                        self.hardware_fault = err
                        self.health.fault(str(err))
                        raise err
            wd = []
            if self.torque_on or check:
                if not self._group_read(self._gsr_wd, 1):
                    return None
                wd = [xl330.to_signed(self._gsr_wd.getData(i, xl330.ADDR_BUS_WATCHDOG, 1), 1) for i in ids]
            if not self._group_read(self._gsr_status, _STATUS_LEN):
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
                wd,
            )
            self.last_status = st
            return st

    def _recover_from_watchdog(self, st: ForearmStatus, fired: list[int]) -> None:
        self._count("watchdog_fires")
        msg = (
            f"{self._where()}: Bus Watchdog fired on servo id(s) {', '.join(map(str, fired))}: no instruction "
            f"packet reached them for more than {self.config.bus_watchdog_ms} ms (this host stalled), so they "
            "stopped where they were. Clearing and re-arming it; the next command ramps from there"
        )
        self.health.fault(msg)
        log.warning("%s", msg)
        try:
            with self._lock:
                for sid in fired:
                    self._write(sid, xl330.ADDR_BUS_WATCHDOG, 1, 0)
                self._cmd_deg = np.array(st.position_deg, dtype=float)
                self._last_cmd_t = self._clock()
                self._ramp_t0 = None
                if self.torque_on:
                    self._send(self._cmd_deg)
                    self._arm_watchdog()
        except DeviceError as exc:
            if isinstance(exc, ForearmLinkError):
                self._note_failure(exc)
            else:
                self.health.fault(f"{msg}; re-arming failed: {exc}")
            return
        self.health.ok()

    def service(self) -> ForearmStatus | None:
        """Read status if read_period_s has passed, or at once while the last read failed (the keeper thread
        does this by itself after connect(); for a caller driving a forearm attached without it)."""
        if not self.connected:
            return None
        due = self._clock() - self._last_status_t >= self.config.read_period_s
        if due or self.health.state is LinkState.STALE:
            return self.read_status()
        return None

    def reboot(self, servo_id: int) -> None:
        """Reboot one servo (clears a hardware error; torque comes back off)."""
        res, err = self._io("reboot", self._pk.reboot, self._ph, servo_id)
        self._check(servo_id, "reboot", res, err & ~p2.ERR_ALERT)
        self.torque_on = False

    # -- keeper thread: keepalive and reconnect ---------------------------------
    def _keeper_loop(self) -> None:
        cfg = self.config
        period = min(cfg.keepalive_s / 2.0, 0.02, cfg.read_period_s)
        while not self._stop.is_set():
            self._tx_event.wait(period)  # woken right after a command went out, else every period
            self._tx_event.clear()
            if self._stop.is_set():
                break
            try:
                self._check_guardian()
                if self.connected:
                    due = self._clock() - self._last_status_t >= cfg.read_period_s
                    if due or self.health.state is LinkState.STALE:
                        self.read_status()  # also feeds the Bus Watchdog
                    elif self.torque_on and time.monotonic() - self._last_tx_mono >= cfg.keepalive_s:
                        # no command went out lately (stale FT stream, paused path): keep the watchdog fed
                        self._count("keepalives")
                        self.read_status()
                elif cfg.reconnect and self.health.state is LinkState.LOST and time.monotonic() >= self._next_reconnect:
                    self._try_reconnect()
            except ForearmHardwareError:
                pass  # reported through the health; torque is off
            except DeviceError as exc:
                log.debug("forearm keeper: %s", exc)
            except Exception:  # a bug here must not end the keepalive silently
                log.exception("forearm keeper failed")
                self.health.fault(f"forearm on {self.port}: internal error in the keeper thread (see the log)")

    def _try_reconnect(self) -> bool:
        """Reopen the same path and re-initialise the servos (they may have been power-cycled)."""
        self._count("reconnect_attempts")
        self._next_reconnect = time.monotonic() + self.config.reconnect_interval_s
        with self._lock:
            try:
                self._open()
                self._setup(enable_torque=self._want_torque)
            except DeviceBusy as exc:
                self._close_port()
                self.health.lost(f"{exc} (the forearm came back, but another program holds its port)")
                return False
            except DeviceError as exc:
                self._close_port()
                why = str(exc)
                if why != self._last_reconnect_error:  # say each new reason once, not every attempt
                    self._last_reconnect_error = why
                    # still unplugged is what LOST already said; anything else is news
                    level = logging.DEBUG if isinstance(exc, DeviceNotFound) else logging.WARNING
                    log.log(level, "forearm on %s: not back yet: %s", self.port, why)
                return False
            self.connected = True
        self._last_reconnect_error = ""
        self.health.ok()
        log.warning(
            "forearm on %s: back (recovery #%d); servos re-initialised, ramping from the present position",
            self.port,
            self.health.snapshot().recoveries,
        )
        return True

    # -- safe state: neutral, torque off, read back -------------------------------
    def _torque_off_all(self) -> list[tuple[int, str]]:
        """Torque off on every servo, confirmed by reading Torque Enable back. Returns the servos where that
        failed (id, why); torque_on becomes False only when every servo confirmed."""
        failed: list[tuple[int, str]] = []
        for sid in self.config.servo_ids:
            try:
                self._write(sid, xl330.ADDR_TORQUE_ENABLE, 1, 0, check_alert=False)
                value = self._read(sid, xl330.ADDR_TORQUE_ENABLE, 1, check_alert=False)
                if value != 0:
                    failed.append((sid, f"Torque Enable reads {value} after writing 0"))
            except DeviceError as exc:
                failed.append((sid, str(exc)))
        if not failed:
            self.torque_on = False
            self._want_torque = False
        else:
            for sid, why in failed:
                log.error("forearm on %s: torque off of servo id %d failed: %s", self.port, sid, why)
        return failed

    def _release_quietly(self) -> None:
        if self._ph is not None and self._pk is not None:
            try:
                self._torque_off_all()
            except Exception:  # best effort on a failed connect
                log.debug("torque off after a failed connect", exc_info=True)

    def read_back_safe(self, retries: int = 1) -> SafeReadback:
        """Torque Enable, Present Position, Goal Position and Bus Watchdog of every servo, read one by one
        (each read tried `retries` more times when no valid reply came). Never raises: a servo that does
        not answer has None values and `error` says why."""
        out = []
        tol = self.config.neutral_tolerance_deg
        for k, sid in enumerate(self.config.servo_ids):
            neutral = float(self.neutral_deg[k])
            vals: dict = {}
            error = ""
            for key, addr, size, signed in (
                ("torque_enable", xl330.ADDR_TORQUE_ENABLE, 1, False),
                ("present_deg", xl330.ADDR_PRESENT_POSITION, 4, True),
                ("goal_deg", xl330.ADDR_GOAL_POSITION, 4, True),
                ("bus_watchdog", xl330.ADDR_BUS_WATCHDOG, 1, True),
            ):
                try:
                    raw = self._read(sid, addr, size, check_alert=False, retries=retries)
                except DeviceError as exc:
                    error = error or str(exc)
                    continue
                v = xl330.to_signed(raw, size) if signed else raw
                vals[key] = v * xl330.DEG_PER_PULSE if key.endswith("_deg") else v
            out.append(ServoReadback(sid, neutral, tol, error=error, **vals))
        rb = SafeReadback(str(self.port), time.monotonic(), tuple(out))
        self.last_readback = rb
        return rb

    def go_neutral_and_release(self) -> SafeReadback:
        """Neutral, wait (up to neutral_settle_s) for the servos to get there, torque off, watchdog off; then
        read every servo back. Raises ForearmSafeError naming the servos that are not torque-off at neutral
        (after having tried every step)."""
        if self._ph is None:
            raise ForearmSafeError(
                f"forearm on {self.port}: cannot reach the servos (the port is lost), so neutral and torque off "
                f"were not confirmed. {FIX_PORT}",
                list(self.config.servo_ids),
            )
        problems: list[str] = []
        not_neutral: list[int] | None = []
        if self.torque_on and self.hardware_fault is None:
            try:
                try:  # a fired Bus Watchdog would leave the neutral goal unwritten (read-only goals)
                    self._clear_fired_watchdogs()
                except ForearmLinkError as exc:
                    log.debug("%s: Bus Watchdog check before neutral: %s", self._where(), exc)
                self.go_neutral()
                deadline = time.monotonic() + self.config.neutral_settle_s  # a real wait, whatever the clock
                while time.monotonic() < deadline:
                    st = self._read_status_once(check=False)
                    # settle closer than the read-back tolerance, so "at neutral" is not decided by noise
                    if st is not None and np.all(
                        np.abs(st.position_deg - self.neutral_deg) < min(1.0, self.config.neutral_tolerance_deg)
                    ):
                        break
                    time.sleep(0.01)
                st = None
                for _ in range(STOP_CONFIRM_TRIES):  # a loaded host may miss one reply: nothing is urgent now
                    st = self._read_status_once(check=False)
                    if st is not None:
                        break
                if st is None:
                    # decided below from each servo's own Present Position register (read_back_safe)
                    problems.append("no status reply to confirm neutral")
                    not_neutral = None
                else:
                    off = np.abs(st.position_deg - self.neutral_deg) > self.config.neutral_tolerance_deg
                    not_neutral = [sid for sid, o in zip(self.config.servo_ids, off) if o]
                    if not_neutral:
                        problems.append(
                            f"neutral not reached within {self.config.neutral_settle_s:g} s by servo id(s) "
                            + ", ".join(map(str, not_neutral))
                        )
            except DeviceError as exc:
                problems.append(f"going to neutral failed: {exc}")
                not_neutral = list(self.config.servo_ids)
                log.error("%s: going to neutral failed (%s); turning torque off", self._where(), exc)
        failed = self._torque_off_all()
        if not failed:
            for sid in self.config.servo_ids:
                try:
                    self._write(sid, xl330.ADDR_BUS_WATCHDOG, 1, 0, check_alert=False)
                except DeviceError:
                    pass  # torque is off: the watchdog no longer acts
        rb = self.read_back_safe(retries=STOP_CONFIRM_TRIES)
        if not_neutral is None:
            # the group read got no reply: each servo's register read-back confirms neutral, or it is not
            not_neutral = [s.servo_id for s in rb.servos if s.at_neutral is not True]
            if not not_neutral:
                problems.remove("no status reply to confirm neutral")
        bad = rb.problems()
        if bad or failed or not_neutral:
            ids = sorted({s.servo_id for s in bad} | {sid for sid, _ in failed} | set(not_neutral))
            err = ForearmSafeError(
                f"forearm on {self.port}: not left safe: "
                + "; ".join(s.describe() for s in rb.servos if s.servo_id in ids)
                + (f" ({'; '.join(problems)})" if problems else "")
                + ". Cut the servos' supply if one still presses",
                ids,
                rb,
            )
            self.safe_error = err
            raise err
        return rb

    def close(self) -> None:
        """Neutral, torque off (both read back: `last_readback`, `safe_error`), close the port. Never raises;
        safe to call twice."""
        self._stop.set()
        self._tx_event.set()
        if self._keeper is not None and self._keeper is not threading.current_thread():
            self._keeper.join(timeout=2.0)
        self._keeper = None
        if self._ph is None:
            # close() is the program's own word that it is done with the forearm: the guardian is for deaths
            self._dismiss_guardian()
            if self.health.state is LinkState.LOST and self.safe_error is None:
                self.safe_error = ForearmSafeError(
                    f"forearm on {self.port}: lost and not back, so neutral and torque off could not be "
                    f"confirmed. {FIX_PORT}",
                    list(self.config.servo_ids),
                )
            return
        try:
            self.go_neutral_and_release()
        except ForearmSafeError as exc:
            log.error("%s", exc)
        except Exception as exc:  # close() must always release the port
            log.error("%s: leaving safe failed: %s", self._where(), exc)
        finally:
            with self._lock:
                self._dismiss_guardian()  # before the port goes: the guardian can never take the bus after us
                self._close_port()
                self.connected = False
            if self.health.state not in (LinkState.LOST, LinkState.FAULT):
                self.health.closed()

    def _close_port(self) -> None:
        with self._lock:
            ph, self._ph = self._ph, None
            if ph is not None:
                try:
                    ph.closePort()
                except Exception:  # already gone
                    pass
