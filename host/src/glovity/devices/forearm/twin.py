"""Twin of the forearm device: four XL330 servos on one Protocol 2.0 bus, served on a pty.

Speaks the real wire protocol (glovity.devices.forearm.protocol2: header, byte
stuffing, CRC-16) so dynamixel-sdk runs against it unchanged. Emulated:

- instructions: ping (unicast and broadcast), read, write, sync write, sync
  read, fast sync read (combined reply, devices.md 1.5) and reboot; others get
  an Instruction Error;
- XL330 control-table semantics (xl330.py): EEPROM items (address < 64) are
  refused with Access Error while torque is on; read-only items with Access
  Error; a write that covers part of an item gets Data Length Error; Goal
  Position outside Min/Max Position Limit in position mode gets Data Limit Error;
  Goal Position written with torque off is acknowledged but ignored; torque-on
  holds the present position; changing Operating Mode resets profile and goal
  current/PWM to their limits; Status Return Level; Return Delay Time (the twin
  really waits 2 us per unit before each reply);
- motion: first-order toward the goal (time constant `time_constant_s`, speed
  capped at the XL330 no-load speed); present current from a spring/contact
  model (a servo that pushes past `contact_pulse` draws stiffness x depth; in
  current-based position mode the servo stops where that reaches Goal Current);
- faults: `inject_hardware_error(id, bits)` sets Hardware Error Status, turns
  torque off and sets the Alert bit in every status packet until a Reboot;
  `drop_replies(n, servo_id)` swallows replies;
- addressing (first-time setup, setup.py): the ID register (7) is writable
  (with torque off) and the servo answers to its new id afterwards; each servo
  has its own Baud Rate register (8) and only hears a client whose port is set
  to that baud. The client's baud is observed, not configured: on Linux,
  termios.tcgetattr on the pty MASTER returns the slave's termios, so the
  speed pyserial/dynamixel-sdk set on the slave is visible to the twin
  (measured on this machine for 9600, 57600, 1 M and 4 M). It is sampled when
  the twin reads the bytes, so a client that writes and changes its baud
  within the twin's read latency could be heard at the new baud (a real
  servo would see garbage); `client_baud_override` replaces the observation
  where termios does not show it, `check_baud = False` turns the check off.
  `add_servo` / `remove_servo` plug a servo into / out of the bus;
- Bus Watchdog (98, xl330.py): armed with 1..127 (x 20 ms) it watches the time
  since the last instruction packet while torque is on; when that exceeds the
  timeout the servo stops, 98 reads -1 and goal writes get Data Range Error
  until 98 is written 0. What "stops" means in the position modes is not
  spelled out by the e-Manual: the twin holds the present position with torque
  on (`watchdog_action = "hold"`: Goal Position := Present Position, profile
  velocity and acceleration 0; ROBOTIS issue DynamixelSDK#584 describes the goal
  being reset on expiry), or turns torque off (`"torque_off"`). Which packets
  restart the timer is UNCONFIRMED too: `watchdog_refresh = "addressed"`
  (packets for this id or broadcast, the default) or `"any"` (every valid
  instruction packet on the bus). Writing 1..127 while the error is set is
  refused (UNCONFIRMED; the driver always writes 0 first). Each expiry is
  logged (warning) and kept in `watchdog_fires`;
- the line: `stall()` / `resume()` (the daisy chain is cut: the servos hear
  nothing and answer nothing, their watchdogs keep running), `garble_replies(n)`
  (the next n replies arrive as random bytes of the same length), and the
  shared `unplug()` / `replug()` (a replug is a power cycle: RAM defaults,
  torque off, watchdog 0) and `inject_garbage(n)`.
"""

from __future__ import annotations

import logging
import math
import random
import struct
import termios
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable

from glovity.devices.forearm import protocol2 as p2
from glovity.devices.forearm import xl330
from glovity.devices.twinport import Twin
from glovity.errors import ConfigError

log = logging.getLogger(__name__)

NO_LOAD_SPEED_PULSE_S = 103.0 / 60.0 * xl330.PULSES_PER_REV  # 103 rpm @ 5 V
# termios speed constants of the XL330 bauds (Linux has all of them up to B4000000)
_TERMIOS_SPEED_TO_BAUD = {getattr(termios, f"B{b}"): b for b in xl330.BAUD_TO_CODE if hasattr(termios, f"B{b}")}


@dataclass
class ContactModel:
    """A soft contact: pushing past `contact_pulse` in `direction` costs `stiffness_ma_per_pulse` per pulse."""

    contact_pulse: float | None = None
    direction: int = 1
    stiffness_ma_per_pulse: float = 2.0
    moving_current_ma: float = 15.0


@dataclass
class ServoSim:
    servo_id: int
    table: bytearray = field(default_factory=lambda: bytearray(xl330.TABLE_SIZE))
    position: float = 2048.0
    velocity: float = 0.0
    contact: ContactModel = field(default_factory=ContactModel)
    responsive: bool = True
    last_instruction_t: float | None = None  # Bus Watchdog: when the last instruction packet reached it

    def __post_init__(self) -> None:
        for item in xl330.CONTROL_TABLE.values():
            self.set(item.name, item.default)
        self.set("id", self.servo_id)
        self.set("present_position", int(round(self.position)))

    def get(self, name: str) -> int:
        it = xl330.CONTROL_TABLE[name]
        raw = int.from_bytes(self.table[it.address : it.address + it.size], "little")
        return xl330.to_signed(raw, it.size) if it.signed else raw

    def set(self, name: str, value: int) -> None:
        it = xl330.CONTROL_TABLE[name]
        self.table[it.address : it.address + it.size] = (int(value) & ((1 << (8 * it.size)) - 1)).to_bytes(
            it.size, "little"
        )

    @property
    def torque_on(self) -> bool:
        return self.get("torque_enable") == 1

    @property
    def alert(self) -> bool:
        return self.get("hardware_error_status") != 0

    @property
    def baud(self) -> int | None:
        """bps of the Baud Rate register (None for a code the XL330 does not have)."""
        return xl330.BAUD_CODES.get(self.get("baud_rate"))


def _check_twin_args(
    servo_ids, baud, return_delay_time, initial_position_deg, time_constant_s, crc_mode, wd_action, wd_refresh
) -> list[int]:
    """Refuse bad constructor parameters with a ConfigError naming the parameter (as `glovity twin forearm`
    reports them); returns the servo ids as a list."""
    where = "twin forearm"
    try:
        ids = [int(i) for i in servo_ids]
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: servo_ids must be integers, got {servo_ids!r}") from None
    if len(set(ids)) != len(ids) or not all(0 <= i <= p2.MAX_ID for i in ids):  # empty: servos come later
        raise ConfigError(f"{where}: servo_ids must be distinct ids 0..{p2.MAX_ID}, got {ids}")
    if isinstance(baud, bool) or baud not in xl330.BAUD_TO_CODE:
        valid = ", ".join(str(b) for b in sorted(xl330.BAUD_TO_CODE))
        raise ConfigError(f"{where}: baud {baud!r} has no XL330 Baud Rate code (valid: {valid})")
    if (
        isinstance(return_delay_time, bool)
        or not isinstance(return_delay_time, int)
        or not 0 <= return_delay_time <= 254
    ):
        raise ConfigError(
            f"{where}: return_delay_time {return_delay_time!r} is out of range (allowed: 0..254, unit 2 us)"
        )
    starts = initial_position_deg if isinstance(initial_position_deg, (list, tuple)) else [initial_position_deg]
    if isinstance(initial_position_deg, (list, tuple)) and len(starts) != len(ids):
        raise ConfigError(f"{where}: initial_position_deg needs {len(ids)} angles, got {len(starts)}")
    for a in starts:
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a) or not -360.0 <= a <= 720.0:
            raise ConfigError(f"{where}: initial_position_deg {a!r} must be a finite angle in -360..720 deg")
    if not isinstance(time_constant_s, (int, float)) or not 0.0 < time_constant_s <= 10.0:
        raise ConfigError(f"{where}: time_constant_s {time_constant_s!r} is out of range (allowed: (0, 10] s)")
    for name, value, allowed in (
        ("fast_read_intermediate_crc", crc_mode, ("running", "block")),
        ("watchdog_action", wd_action, ("hold", "torque_off")),
        ("watchdog_refresh", wd_refresh, ("addressed", "any")),
    ):
        if value not in allowed:
            raise ConfigError(f"{where}: {name} must be one of {', '.join(allowed)}, got {value!r}")
    return ids


class ForearmTwin(Twin):
    """Four XL330-M288-T servos (model 1200) on a pty; see the module docstring."""

    device = "forearm"
    tick_period_s = 0.005  # motion and the Bus Watchdog advance even when the bus is quiet

    def __init__(
        self,
        servo_ids=(1, 2, 3, 4),
        baud: int = 1_000_000,
        return_delay_time: int = 250,
        initial_position_deg: float | list[float] = 180.0,
        time_constant_s: float = 0.03,
        fast_read_intermediate_crc: str = "running",
        watchdog_action: str = "hold",
        watchdog_refresh: str = "addressed",
    ) -> None:
        super().__init__()
        ids = _check_twin_args(
            servo_ids,
            baud,
            return_delay_time,
            initial_position_deg,
            time_constant_s,
            fast_read_intermediate_crc,
            watchdog_action,
            watchdog_refresh,
        )
        self.baud = baud
        self.time_constant_s = time_constant_s
        self.fast_read_intermediate_crc = fast_read_intermediate_crc
        self.watchdog_action = watchdog_action
        self.watchdog_refresh = watchdog_refresh
        self.supports_fast_sync_read = True  # False: firmware without 0x8A (the broadcast gets no reply)
        starts = (
            list(initial_position_deg)
            if isinstance(initial_position_deg, (list, tuple))
            else [initial_position_deg] * len(ids)
        )
        self._lock = threading.RLock()
        self.servos: dict[int, ServoSim] = {}
        for sid, deg in zip(ids, starts):
            s = ServoSim(sid, position=deg / xl330.DEG_PER_PULSE)
            s.set("present_position", int(round(s.position)))
            s.set("goal_position", int(round(s.position)))
            s.set("baud_rate", xl330.BAUD_TO_CODE[baud])
            s.set("return_delay_time", return_delay_time)
            self.servos[sid] = s
        self._parser = p2.PacketParser()
        self._last_t: float | None = None
        self._drop: dict[int | None, int] = {}
        self.counts: dict[str, int] = {}
        self.sync_writes = 0
        self.crc_errors = 0
        self.replies_dropped = 0
        self.on_sync_write: Callable[[float, dict[int, int]], None] | None = None
        # line faults and the Bus Watchdog
        self.watchdog_fires: list[tuple[int, float, float]] = []  # (servo id, silence before it, monotonic t)
        self._stalled = False
        self.stalled_bytes = 0  # bytes sent while the line was cut
        self._garble = 0
        self.garbled_replies = 0
        self._rng = random.Random(0)
        # baud emulation (see the module docstring)
        self.check_baud = True
        self.client_baud_override: int | None = None
        self.baud_mismatch_bytes = 0  # bytes no servo could hear (client at another baud)
        self._line_baud: int | None = None
        # Which id the status of an ID write carries: "new" (the servo has already changed)
        # or "old". What XL330 firmware does is UNCONFIRMED; setup.py verifies by ping either way.
        self.id_write_status_id = "new"

    # -- client-facing helpers (tests, CLI) -------------------------------
    def settings(self) -> dict:
        info = {"baud": self.baud, "servo_ids": sorted(self.servos), "model": xl330.MODEL_NUMBER, "protocol": 2.0}
        bauds = {sid: s.baud for sid, s in sorted(self.servos.items())}
        if any(b != self.baud for b in bauds.values()):
            info["servo_bauds"] = {str(k): v for k, v in bauds.items()}
        return info

    def add_servo(
        self,
        servo_id: int = 1,
        baud: int = 57_600,
        return_delay_time: int = 250,
        model_number: int = xl330.MODEL_NUMBER,
        position_deg: float = 180.0,
    ) -> ServoSim:
        """Plug a servo into the bus; the defaults are a new XL330 out of the box (id 1, 57600 bps)."""
        if baud not in xl330.BAUD_TO_CODE:
            raise ConfigError(
                f"twin forearm: baud {baud} has no XL330 Baud Rate code (valid: {sorted(xl330.BAUD_TO_CODE)})"
            )
        s = ServoSim(servo_id, position=position_deg / xl330.DEG_PER_PULSE)
        s.set("goal_position", int(round(s.position)))
        s.set("baud_rate", xl330.BAUD_TO_CODE[baud])
        s.set("return_delay_time", return_delay_time)
        s.set("model_number", model_number)
        return self.plug_in(s)

    def plug_in(self, servo: ServoSim) -> ServoSim:
        """Put a servo (e.g. one removed earlier) on the bus. Two servos with one id would collide on a
        real bus; the twin does not emulate that and raises ValueError."""
        with self._lock:
            if servo.servo_id in self.servos:
                raise ValueError(f"forearm twin: a servo with id {servo.servo_id} is already on the bus")
            self.servos[servo.servo_id] = servo
            return servo

    def remove_servo(self, servo_id: int) -> ServoSim:
        """Unplug a servo; it keeps its registers (plug_in puts it back)."""
        with self._lock:
            return self.servos.pop(servo_id)

    def client_baud(self) -> int | None:
        """The baud the client's port is set to: the override, else the pty's termios speed."""
        if self.client_baud_override is not None:
            return self.client_baud_override
        try:
            speed = termios.tcgetattr(self.port.fileno())[4]
        except (OSError, termios.error):
            return None
        return _TERMIOS_SPEED_TO_BAUD.get(speed)

    def _hears(self, s: ServoSim) -> bool:
        """The servo is plugged in and the line runs at its baud."""
        if not s.responsive:
            return False
        return not self.check_baud or self._line_baud is None or s.baud == self._line_baud

    def servo(self, servo_id: int) -> ServoSim:
        return self.servos[servo_id]

    def register(self, servo_id: int, name: str) -> int:
        with self._lock:
            self._advance(time.monotonic())
            return self.servos[servo_id].get(name)

    def goal_positions_deg(self) -> list[float]:
        with self._lock:
            return [s.get("goal_position") * xl330.DEG_PER_PULSE for _, s in sorted(self.servos.items())]

    def present_positions_deg(self) -> list[float]:
        with self._lock:
            self._advance(time.monotonic())
            return [s.position * xl330.DEG_PER_PULSE for _, s in sorted(self.servos.items())]

    def move_by_hand(self, servo_id: int, angle_deg: float) -> None:
        """The wearer moves a servo with torque off (used by calibration tests)."""
        with self._lock:
            s = self.servos[servo_id]
            if s.torque_on:
                raise RuntimeError(f"servo {servo_id} has torque on; it cannot be moved by hand")
            s.position = angle_deg / xl330.DEG_PER_PULSE
            s.set("present_position", int(round(s.position)))

    def set_contact(
        self, servo_id: int, contact_deg: float | None, direction: int = 1, stiffness_ma_per_deg: float = 20.0
    ) -> None:
        with self._lock:
            c = self.servos[servo_id].contact
            c.contact_pulse = None if contact_deg is None else contact_deg / xl330.DEG_PER_PULSE
            c.direction = 1 if direction >= 0 else -1
            c.stiffness_ma_per_pulse = stiffness_ma_per_deg * xl330.DEG_PER_PULSE

    def inject_hardware_error(self, servo_id: int, bits: int = xl330.HW_OVERLOAD) -> None:
        """Shutdown as the firmware does it: error bits set, torque off, Alert in every status."""
        with self._lock:
            s = self.servos[servo_id]
            s.set("hardware_error_status", s.get("hardware_error_status") | bits)
            s.set("torque_enable", 0)

    def fire_bus_watchdog(self, servo_id: int) -> None:
        """Fire that servo's Bus Watchdog now, as a host stall longer than its time would (98 := -1, it stops
        where it is, its goals read-only until 98 is written)."""
        with self._lock:
            self._fire_watchdog(self.servos[servo_id], time.monotonic())

    def drop_replies(self, count: int, servo_id: int | None = None) -> None:
        """Swallow the next `count` replies (of one servo, or of any)."""
        with self._lock:
            self._drop[servo_id] = self._drop.get(servo_id, 0) + count

    def stall(self) -> None:
        """The daisy chain is cut: no servo hears or answers anything until resume() (their Bus
        Watchdogs keep counting)."""
        with self._lock:
            self._stalled = True

    def resume(self) -> None:
        with self._lock:
            self._stalled = False

    def garble_replies(self, count: int) -> None:
        """The next `count` replies reach the host as random bytes of the same length (a noisy line)."""
        with self._lock:
            self._garble += count

    def on_replug(self) -> None:
        """The U2D2 and the servos were power-cycled: RAM back to defaults, torque off, watchdog off."""
        with self._lock:
            self._parser = p2.PacketParser()
            self._stalled = False
            self._garble = 0
            for s in self.servos.values():
                self._reboot(s)

    def tick(self, now_s: float) -> None:
        with self._lock:
            self._advance(now_s)

    def set_responsive(self, servo_id: int, responsive: bool) -> None:
        """An unplugged servo: it neither acts on nor answers anything."""
        with self._lock:
            self.servos[servo_id].responsive = responsive

    # -- physics ----------------------------------------------------------
    def _watchdog_deadline(self, s: ServoSim) -> float | None:
        wd = s.get("bus_watchdog")
        if wd <= 0 or not s.torque_on or s.last_instruction_t is None:
            return None
        return s.last_instruction_t + wd * xl330.BUS_WATCHDOG_UNIT_MS / 1000.0

    def _fire_watchdog(self, s: ServoSim, t: float) -> None:
        silence_s = t - (s.last_instruction_t or t)
        s.set("bus_watchdog", xl330.BUS_WATCHDOG_ERROR)
        s.set("goal_position", int(round(s.position)))  # stop where it is
        s.set("profile_velocity", 0)
        s.set("profile_acceleration", 0)
        if self.watchdog_action == "torque_off":
            s.set("torque_enable", 0)
        self.watchdog_fires.append((s.servo_id, silence_s, t))
        log.warning(
            "forearm twin: Bus Watchdog fired on servo %d after %.1f ms without an instruction packet (%s)",
            s.servo_id,
            1000.0 * silence_s,
            "holding its position, torque on" if self.watchdog_action == "hold" else "torque off",
        )

    def _advance(self, now: float) -> None:
        # A watchdog that expired since the last update acts at its own time, not at `now`.
        while True:
            due = [(d, s) for s in self.servos.values() if (d := self._watchdog_deadline(s)) is not None and d < now]
            if not due:
                break
            t_fire, s = min(due, key=lambda x: x[0])
            self._advance_motion(max(t_fire, self._last_t or t_fire))
            self._fire_watchdog(s, t_fire)
        self._advance_motion(now)

    def _advance_motion(self, now: float) -> None:
        if self._last_t is None:
            self._last_t = now
            return
        dt = now - self._last_t
        if dt < 0.0005:
            return  # sub-millisecond steps change nothing measurable; bytes arrive in bursts of chunks
        self._last_t = now
        alpha = 1.0 - math.exp(-dt / max(self.time_constant_s, 1e-6))
        vmax = NO_LOAD_SPEED_PULSE_S * dt
        for s in self.servos.values():
            c = s.contact
            mode = s.get("operating_mode")
            old = s.position
            if s.torque_on and mode in (
                xl330.MODE_POSITION,
                xl330.MODE_EXTENDED_POSITION,
                xl330.MODE_CURRENT_BASED_POSITION,
            ):
                target = float(s.get("goal_position"))
                if mode == xl330.MODE_CURRENT_BASED_POSITION and c.contact_pulse is not None:
                    i_cap = abs(s.get("goal_current")) * xl330.CURRENT_UNIT_MA
                    reach = c.contact_pulse + c.direction * i_cap / max(c.stiffness_ma_per_pulse, 1e-9)
                    target = min(target, reach) if c.direction > 0 else max(target, reach)
                step = (target - s.position) * alpha
                step = max(-vmax, min(vmax, step))
                s.position += step
                if abs(target - s.position) < 0.5:
                    s.position = target  # settled (within the encoder resolution)
            s.velocity = (s.position - old) / dt
            depth = 0.0 if c.contact_pulse is None else max(0.0, (s.position - c.contact_pulse) * c.direction)
            current = c.direction * c.stiffness_ma_per_pulse * depth if s.torque_on else 0.0
            if s.torque_on and abs(s.velocity) > 1.0:
                current += math.copysign(c.moving_current_ma, s.velocity)
            if mode == xl330.MODE_CURRENT_BASED_POSITION:
                cap = abs(s.get("goal_current")) * xl330.CURRENT_UNIT_MA
                current = max(-cap, min(cap, current))
            s.set("present_position", int(round(s.position)))
            s.set("present_velocity", int(round(s.velocity / xl330.PULSES_PER_REV * 60.0 / 0.229)))
            s.set("present_current", int(round(current / xl330.CURRENT_UNIT_MA)))
            s.set("moving", 1 if abs(s.velocity) > 1.0 else 0)
            s.set("realtime_tick", int(now * 1000) % 32768)

    # -- wire ---------------------------------------------------------------
    def on_rx(self, data: bytes, now_s: float) -> None:
        with self._lock:
            if self._stalled:
                self.stalled_bytes += len(data)
                self._advance(now_s)
                return
            self._line_baud = self.client_baud() if self.check_baud else None
            if not any(self._hears(s) for s in self.servos.values()):
                # No servo runs at the client's baud: on a real bus they see framing garbage.
                self.baud_mismatch_bytes += len(data)
                self._advance(now_s)
                return
            bad_before = self._parser.crc_errors
            packets = self._parser.feed(data)
            if self._parser.crc_errors != bad_before:
                self.crc_errors += self._parser.crc_errors - bad_before
                bad = self._parser.last_bad
                if bad and bad[0] in self.servos and self._hears(self.servos[bad[0]]):
                    self._reply(self.servos[bad[0]], p2.ERR_CRC)
            self._advance(now_s)
            for pkt in packets:
                if pkt.is_status:
                    continue
                self._refresh_watchdogs(pkt.packet_id, now_s)
                name = p2.INSTRUCTION_NAMES.get(pkt.instruction, f"0x{pkt.instruction:02x}")
                self.counts[name] = self.counts.get(name, 0) + 1
                try:
                    self._handle(pkt, now_s)
                except (ValueError, struct.error) as exc:
                    log.debug("forearm twin: malformed %s: %s", name, exc)
                    s = self.servos.get(pkt.packet_id)
                    if s is not None:
                        self._reply(s, p2.ERR_DATA_LENGTH)

    def _refresh_watchdogs(self, packet_id: int, now: float) -> None:
        """A valid instruction packet restarts the Bus Watchdog of the servos it reaches."""
        for s in self.servos.values():
            if not self._hears(s):
                continue
            if self.watchdog_refresh == "any" or packet_id in (s.servo_id, p2.BROADCAST_ID):
                s.last_instruction_t = now

    def _targets(self, packet_id: int) -> list[ServoSim]:
        if packet_id == p2.BROADCAST_ID:
            return [s for _, s in sorted(self.servos.items()) if self._hears(s)]
        s = self.servos.get(packet_id)
        return [s] if s is not None and self._hears(s) else []

    def _should_drop(self, servo_id: int | None) -> bool:
        for key in (servo_id, None):
            if self._drop.get(key, 0) > 0:
                self._drop[key] -= 1
                self.replies_dropped += 1
                return True
        return False

    def _error_byte(self, s: ServoSim, error: int = 0) -> int:
        return (error & 0x7F) | (p2.ERR_ALERT if s.alert else 0)

    def _reply(self, s: ServoSim, error: int = 0, params: bytes = b"", reply_id: int | None = None) -> None:
        if self._should_drop(s.servo_id):
            return
        delay_s = s.get("return_delay_time") * xl330.RETURN_DELAY_UNIT_US * 1e-6
        if delay_s > 0:
            time.sleep(delay_s)
        # A status is sent at the baud the request came in at (a Baud Rate write takes effect after it).
        self._send_reply(
            p2.build_status(s.servo_id if reply_id is None else reply_id, self._error_byte(s, error), params)
        )

    def _send_reply(self, packet: bytes) -> None:
        if self._garble > 0:
            self._garble -= 1
            self.garbled_replies += 1
            packet = self._rng.randbytes(len(packet))
        self.send(packet)

    def _handle(self, pkt: p2.Packet, now: float) -> None:
        inst, pid = pkt.instruction, pkt.packet_id
        unicast = pid != p2.BROADCAST_ID
        if inst == p2.INST_PING:
            for s in self._targets(pid):  # broadcast: every servo answers in turn
                self._reply(s, 0, struct.pack("<HB", s.get("model_number"), s.get("firmware_version")))
        elif inst == p2.INST_READ:
            address, length = struct.unpack_from("<HH", pkt.params)
            for s in self._targets(pid) if unicast else []:
                if s.get("status_return_level") < 1:
                    continue
                if length == 0 or address + length > xl330.TABLE_SIZE:
                    self._reply(s, p2.ERR_ACCESS)
                else:
                    self._reply(s, 0, bytes(s.table[address : address + length]))
        elif inst == p2.INST_WRITE:
            if len(pkt.params) < 3:
                raise ValueError("write needs an address and data")
            address = pkt.params[0] | (pkt.params[1] << 8)
            for s in self._targets(pid):
                level = s.get("status_return_level")  # the level when the write arrived (UNCONFIRMED)
                old_id = s.servo_id
                err = self._write(s, address, pkt.params[2:])
                if unicast and level >= 2:
                    self._reply(s, err, reply_id=old_id if self.id_write_status_id == "old" else None)
        elif inst == p2.INST_SYNC_WRITE:
            address, length, items = p2.parse_sync_write_params(pkt.params)
            applied = {}
            for sid, data in items:
                s = self.servos.get(sid)
                if s is not None and self._hears(s):
                    if self._write(s, address, data) == 0:
                        applied[sid] = int.from_bytes(data, "little", signed=True)
            self.sync_writes += 1
            if self.on_sync_write is not None:
                self.on_sync_write(now, applied)
        elif inst in (p2.INST_SYNC_READ, p2.INST_FAST_SYNC_READ):
            if inst == p2.INST_FAST_SYNC_READ and not self.supports_fast_sync_read:
                return
            address, length, ids = p2.parse_sync_read_params(pkt.params)
            if length == 0 or address + length > xl330.TABLE_SIZE:
                return
            if inst == p2.INST_SYNC_READ:
                for sid in ids:
                    s = self.servos.get(sid)
                    if s is not None and self._hears(s) and s.get("status_return_level") >= 1:
                        self._reply(s, 0, bytes(s.table[address : address + length]))
                return
            # Fast: one combined packet; a missing servo leaves the whole reply out (UNCONFIRMED).
            blocks = []
            for sid in ids:
                s = self.servos.get(sid)
                if s is None or not self._hears(s) or self._should_drop(sid):
                    return
                blocks.append((self._error_byte(s), sid, bytes(s.table[address : address + length])))
            if self._should_drop(None):
                return
            delay_s = max(s.get("return_delay_time") for s in self.servos.values()) * 2e-6
            if delay_s > 0:
                time.sleep(delay_s)
            self._send_reply(p2.build_fast_sync_read_status(blocks, self.fast_read_intermediate_crc))
        elif inst == p2.INST_REBOOT:
            for s in self._targets(pid):
                if unicast:
                    self._reply(s, 0)
                self._reboot(s)
        else:
            for s in self._targets(pid) if unicast else []:
                self._reply(s, p2.ERR_INSTRUCTION)

    def _reboot(self, s: ServoSim) -> None:
        eeprom = bytes(s.table[: xl330.EEPROM_END])
        for item in xl330.CONTROL_TABLE.values():
            if not item.eeprom:
                s.set(item.name, item.default)
        s.table[: xl330.EEPROM_END] = eeprom
        s.set("goal_position", int(round(s.position)))
        s.set("present_position", int(round(s.position)))
        s.set("goal_current", s.get("current_limit"))
        s.set("goal_pwm", s.get("pwm_limit"))
        s.last_instruction_t = None

    def _write(self, s: ServoSim, address: int, data: bytes) -> int:
        """Validate and apply one write; returns the status error number (0 = ok)."""
        length = len(data)
        if length == 0 or address + length > xl330.TABLE_SIZE:
            return p2.ERR_ACCESS
        items = xl330.items_in(address, length)
        if any(i.address < address or i.address + i.size > address + length for i in items):
            return p2.ERR_DATA_LENGTH  # part of a multi-byte item
        if sum(i.size for i in items) != length:
            return p2.ERR_ACCESS  # covers an undefined address
        values = {}
        for it in items:
            raw = data[it.address - address : it.address - address + it.size]
            values[it.name] = int.from_bytes(raw, "little", signed=it.signed)
            if it.access != "RW":
                return p2.ERR_ACCESS
            if it.eeprom and s.torque_on:
                return p2.ERR_ACCESS
        if s.get("bus_watchdog") == xl330.BUS_WATCHDOG_ERROR and any(n in xl330.GOAL_ITEMS for n in values):
            return p2.ERR_DATA_RANGE  # goals are read-only until 98 is written 0
        err = self._check_values(s, values)
        if err:
            return err
        for name, v in values.items():
            if name == "goal_position" and not s.torque_on:
                continue  # acknowledged, ignored (no motion while torque is off)
            if name == "torque_enable" and v == 1 and not s.torque_on:
                s.set("goal_position", int(round(s.position)))  # hold where it is
            s.set(name, v)
            if name == "id" and v != s.servo_id:
                if v in self.servos:  # two servos with one id collide on a real bus; the twin keeps one
                    log.warning(
                        "forearm twin: servo %d took id %d, which servo %d had; that one is now off the bus",
                        s.servo_id,
                        v,
                        v,
                    )
                self.servos.pop(s.servo_id, None)
                s.servo_id = v
                self.servos[v] = s
            if name == "operating_mode":
                s.set("profile_velocity", 0)
                s.set("profile_acceleration", 0)
                s.set("goal_current", s.get("current_limit"))
                s.set("goal_pwm", s.get("pwm_limit"))
        return 0

    def _check_values(self, s: ServoSim, values: dict[str, int]) -> int:
        def cur(name):
            return values.get(name, s.get(name))

        for name, v in values.items():
            if name == "torque_enable":
                if v not in (0, 1):
                    return p2.ERR_DATA_RANGE
                if v == 1 and s.alert:
                    return p2.ERR_RESULT_FAIL  # shutdown: only a reboot restores torque
            elif name == "bus_watchdog":
                if not 0 <= v <= xl330.BUS_WATCHDOG_MAX:
                    return p2.ERR_DATA_RANGE
                if v and s.get("bus_watchdog") == xl330.BUS_WATCHDOG_ERROR:
                    return p2.ERR_DATA_RANGE  # re-arming needs the error cleared first (UNCONFIRMED)
            elif name == "operating_mode" and v not in xl330.OPERATING_MODES:
                return p2.ERR_DATA_RANGE
            elif name == "baud_rate" and v not in xl330.BAUD_CODES:
                return p2.ERR_DATA_RANGE
            elif name == "id" and not 0 <= v <= p2.MAX_ID:
                return p2.ERR_DATA_RANGE
            elif name == "return_delay_time" and v > 254:
                return p2.ERR_DATA_RANGE
            elif name in ("min_position_limit", "max_position_limit") and not 0 <= v <= xl330.POSITION_MAX:
                return p2.ERR_DATA_RANGE
            elif name == "current_limit" and not 0 <= v <= xl330.CURRENT_LIMIT_MAX:
                return p2.ERR_DATA_RANGE
            elif name == "goal_current" and abs(v) > cur("current_limit"):
                return p2.ERR_DATA_LIMIT
            elif name == "goal_position":
                mode = cur("operating_mode")
                if mode == xl330.MODE_POSITION:
                    if not cur("min_position_limit") <= v <= cur("max_position_limit"):
                        return p2.ERR_DATA_LIMIT
                elif abs(v) > xl330.EXTENDED_POSITION_LIMIT:
                    return p2.ERR_DATA_LIMIT
        return 0
