"""RH56 twin: the RS-485 custom protocol served on a pseudo-terminal.

Each DOF has a virtual actuator that moves toward ANGLE_SET at SPEED_SET
(SPEED_SET 1000 is about 800 ms for the full 0..1000 stroke, devices.md 6.3).
The finger follows the actuator until it meets the virtual object at its
contact angle; past contact the finger stays at the object and FORCE_ACT
rises with the actuator's overtravel (``stiffness_g_per_unit``), so the
reported force keeps rising while the command keeps closing. When FORCE_ACT
reaches FORCE_SET the actuator stops (STATUS 3 "force reached").

Faults for tests: `inject_error` sets ERROR bits (the DOF stops, STATUS 7),
`drop_replies(n)` swallows the next n replies, `corrupt_replies(n)` sends the
next n with a wrong checksum, `stall()` stops answering until `stall(False)`.
CLEAR_ERROR (1004) clears every bit except over-temperature, as the manual says.
From the twin harness: `unplug()` / `replug()` (the replugged hand is power-cycled:
its *_SET registers are back at their defaults, the fingers stay where they were)
and `inject_garbage(n)`.

Constructor parameters are checked like a config: a bad one raises ConfigError
naming the parameter and its allowed values.

``plant`` (optional, see `HandPlant`) hands the fingers to a physics world: the twin still moves
each actuator toward ANGLE_SET at SPEED_SET and stops it when FORCE_ACT reaches FORCE_SET, but the
actuator positions become the world's joint targets, and ANGLE_ACT and FORCE_ACT are what the world
measures (joint angles, contact force at the fingertip pads). Without a plant the virtual objects
above decide, as before.

``wire_time=True`` delays each reply by the time request and reply take on a
real 115 200 bps line, so bus-rate figures measured on the twin are close to
the wire-limited rates of real hardware (hand processing time is UNCONFIRMED
and not modelled beyond ``processing_s``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

from glovity.devices.rh56 import codec as c
from glovity.devices.twinport import Twin
from glovity.errors import ConfigError

log = logging.getLogger(__name__)

FULL_STROKE_S_AT_SPEED_1000 = 0.8


@dataclass(frozen=True)
class VirtualObject:
    """Contact angle per DOF (None: this DOF never touches it) and contact stiffness."""

    name: str
    contact: tuple[float | None, ...]
    stiffness_g_per_unit: float = 8.0

    @staticmethod
    def cylinder(contact: float = 450.0) -> VirtualObject:
        """A cylinder held in the whole hand: the four fingers and the thumb bend touch it."""
        return VirtualObject("cylinder", (contact, contact, contact, contact, 600.0, None))

    @staticmethod
    def card(index: float = 520.0, thumb_bend: float = 480.0) -> VirtualObject:
        """A thin card between thumb and index: only those two close on it."""
        return VirtualObject("card", (None, None, None, index, thumb_bend, None))


class HandPlant(Protocol):
    """Where the fingers physically are: a physics world (glovity.world.devices.WorldHand)."""

    def command(self, actuator: Sequence[float]) -> None:
        """Six actuator positions in ANGLE units (0 closed .. 1000 open): the world's joint targets."""
        ...

    def read(self) -> tuple[Sequence[float], Sequence[float]]:
        """(six measured angles in ANGLE units, six fingertip forces in grams, FORCE_ACT's unit)."""
        ...


@dataclass
class _Dof:
    actuator: float = 1000.0  # where the motor would put the finger without an object
    angle: float = 1000.0  # where the finger is
    force_g: float = 0.0
    status: int = 2
    error: int = 0


@dataclass
class RH56TwinStats:
    requests: int = 0
    reads: int = 0
    writes: int = 0
    angle_writes: int = 0
    bad_requests: int = 0
    bad_checksums: int = 0  # requests dropped by the twin's parser
    other_id: int = 0
    dropped_replies: int = 0
    corrupted_replies: int = 0
    stalled_requests: int = 0  # requests left unanswered by stall()
    power_cycles: int = 0  # replug() after unplug()
    write_log: list = field(default_factory=list)  # (t, addr, values) of the last writes


class RH56Twin(Twin):
    """Emulated Inspire RH56 serving the RS-485 protocol on a pty."""

    device = "rh56"
    tick_period_s = 0.002

    def __init__(
        self,
        hand_id: int = 1,
        baud: int = 115200,
        obj: VirtualObject | None = None,
        ack_payload: bytes = b"\x01",
        baud_register: int = 1002,
        wire_time: bool = True,
        processing_s: float = 0.0,
        temperature_c: int = 35,
        plant: HandPlant | None = None,
    ):
        _check_params(hand_id, baud, ack_payload, baud_register, processing_s, temperature_c)
        super().__init__()
        self.hand_id = hand_id
        self.baud = baud
        self.ack_payload = bytes(ack_payload)
        self.baud_register = baud_register
        self.wire_time = wire_time
        self.processing_s = processing_s
        self._lock = threading.Lock()
        self._obj = obj
        self._plant = plant
        self._dofs = [_Dof() for _ in range(c.N_DOF)]
        self._angle_set = [1000] * c.N_DOF
        self._speed = [1000] * c.N_DOF
        self._force_set = [1000] * c.N_DOF
        self._temp = [temperature_c] * c.N_DOF
        self._mem = bytearray(2400)  # plain RW registers (ids, defaults, limits)
        self._mem[c.HAND_ID.addr] = hand_id
        self._mem[baud_register] = 0
        self._parser = c.FrameParser(c.REQUEST_HEADER)
        self._drop = 0
        self._corrupt = 0
        self._stalled = False
        self._last_t: float | None = None
        self.stats = RH56TwinStats()

    def settings(self) -> dict:
        return {"baud": self.baud, "hand_id": self.hand_id}

    # -- test and demo controls -----------------------------------------------
    def set_object(self, obj: VirtualObject | None) -> None:
        with self._lock:
            self._obj = obj

    def inject_error(self, dof: int, bits: int) -> None:
        with self._lock:
            self._dofs[dof].error |= bits
            self._step(0.0)

    def drop_replies(self, n: int) -> None:
        with self._lock:
            self._drop += n

    def corrupt_replies(self, n: int) -> None:
        with self._lock:
            self._corrupt += n

    # -- fault injection (besides the harness's unplug/replug/inject_garbage) -----------
    def stall(self, on: bool = True) -> None:
        """Hang until stall(False): requests are read and dropped, neither applied nor answered."""
        with self._lock:
            self._stalled = bool(on)

    def on_replug(self) -> None:
        """Power-cycled: the *_SET registers are back at their defaults and half-received bytes
        are gone; the fingers stay where they were (a motor without power does not move)."""
        with self._lock:
            for i, d in enumerate(self._dofs):
                d.actuator = d.angle
                d.force_g = 0.0
                d.error &= c.ERR_OVER_TEMP  # a hot motor is still hot
                self._angle_set[i] = round(d.angle)
            self._speed = [1000] * c.N_DOF
            self._force_set = [1000] * c.N_DOF
            self._drop = self._corrupt = 0
            self._last_t = None
            self._parser.reset()
            self.stats.power_cycles += 1

    # ------------------------------------------------------------------------------
    def angle_set(self) -> tuple[int, ...]:
        with self._lock:
            return tuple(self._angle_set)

    def angles(self) -> tuple[float, ...]:
        with self._lock:
            return tuple(d.angle for d in self._dofs)

    def forces_g(self) -> tuple[float, ...]:
        with self._lock:
            return tuple(d.force_g for d in self._dofs)

    def errors(self) -> tuple[int, ...]:
        with self._lock:
            return tuple(d.error for d in self._dofs)

    # -- physics ------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        with self._lock:
            dt = 0.0 if self._last_t is None else min(0.05, now_s - self._last_t)
            self._last_t = now_s
            self._step(dt)

    def _step(self, dt: float) -> None:
        if self._plant is not None:
            self._step_plant(dt)
            return
        obj = self._obj
        for i, d in enumerate(self._dofs):
            contact = obj.contact[i] if obj is not None else None
            k = obj.stiffness_g_per_unit if obj is not None else 0.0
            target = float(self._angle_set[i])
            rate = self._speed[i] * (1000.0 / FULL_STROKE_S_AT_SPEED_1000) / 1000.0  # units/s
            moving = False
            if d.error:
                d.status = 7  # actuator fault stop
            else:
                step = rate * dt
                delta = target - d.actuator
                closing = delta < 0
                force_limited = (
                    closing and contact is not None and d.actuator <= contact and d.force_g >= self._force_set[i]
                )
                if abs(delta) > 1e-9 and not force_limited:
                    moved = max(-step, min(step, delta))
                    new = d.actuator + moved
                    if closing and contact is not None and new < contact:
                        # Stop where the force threshold is reached.
                        floor = contact - self._force_set[i] / max(k, 1e-9)
                        new = max(new, floor)
                    d.actuator = new
                    moving = abs(new - target) > 1e-6
            if contact is not None and d.actuator < contact:
                d.angle = contact
                d.force_g = min(k * (contact - d.actuator), 1500.0)
            else:
                d.angle = d.actuator
                d.force_g = 0.0
            if not d.error:
                if d.force_g > 0 and d.force_g >= self._force_set[i] - 1e-6:
                    d.status = 3
                elif moving:
                    d.status = 1 if target < d.angle else 0
                else:
                    d.status = 2

    def _step_plant(self, dt: float) -> None:
        """The actuators as above; angle and force come from the plant (no virtual object)."""
        angles, forces = self._plant.read()
        for i, d in enumerate(self._dofs):
            d.angle = float(angles[i])
            d.force_g = float(forces[i])
            target = float(self._angle_set[i])
            moving = False
            if d.error:
                d.status = 7  # actuator fault stop: the actuator holds where it is
            else:
                rate = self._speed[i] * (1000.0 / FULL_STROKE_S_AT_SPEED_1000) / 1000.0
                delta = target - d.actuator
                force_limited = delta < 0 and d.force_g >= self._force_set[i]
                if abs(delta) > 1e-9 and not force_limited:
                    d.actuator += max(-rate * dt, min(rate * dt, delta))
                    moving = abs(d.actuator - target) > 1e-6
                if d.force_g > 0 and d.force_g >= self._force_set[i] - 1e-6:
                    d.status = 3
                elif moving:
                    d.status = 1 if target < d.angle else 0
                else:
                    d.status = 2
        self._plant.command([d.actuator for d in self._dofs])

    # -- protocol -------------------------------------------------------------
    def on_rx(self, data: bytes, now_s: float) -> None:
        for frame in self._parser.feed(data):
            self.stats.requests += 1
            if frame.hand_id != self.hand_id:
                self.stats.other_id += 1
                continue
            req_len = len(frame.payload) + c.FRAME_OVERHEAD
            with self._lock:
                stalled = self._stalled
                if stalled:
                    self.stats.stalled_requests += 1
            if stalled:  # hung: the request is neither applied nor answered
                continue
            reply = self._handle(frame, now_s)
            if reply is None:
                continue
            with self._lock:
                if self._drop > 0:
                    self._drop -= 1
                    self.stats.dropped_replies += 1
                    continue
                if self._corrupt > 0:
                    self._corrupt -= 1
                    self.stats.corrupted_replies += 1
                    reply = reply[:-1] + bytes(((reply[-1] + 1) & 0xFF,))
            if self.wire_time:
                time.sleep(c.wire_time_s(req_len + len(reply), self.baud) + self.processing_s)
            self.send(reply)
        self.stats.bad_checksums = self._parser.bad_checksums

    def _handle(self, frame: c.Frame, now_s: float) -> bytes | None:
        if frame.is_read:
            if len(frame.payload) != 1:
                self.stats.bad_requests += 1
                return None
            n = frame.payload[0]
            self.stats.reads += 1
            with self._lock:
                data = self._read_bytes(frame.addr, n)
            if data is None:
                self.stats.bad_requests += 1
                return None
            return c.build_reply(self.hand_id, c.CMD_READ, frame.addr, data)
        if frame.is_write:
            self.stats.writes += 1
            with self._lock:
                ok = self._write_bytes(frame.addr, frame.payload, now_s)
            if not ok:
                self.stats.bad_requests += 1
                return None
            return c.build_reply(self.hand_id, c.CMD_WRITE, frame.addr, self.ack_payload)
        self.stats.bad_requests += 1
        return None

    def _group_bytes(self) -> dict[int, bytes]:
        d = self._dofs
        enc = c.encode_values
        return {
            c.ANGLE_SET.addr: enc(c.ANGLE_SET, self._angle_set),
            c.FORCE_SET.addr: enc(c.FORCE_SET, self._force_set),
            c.SPEED_SET.addr: enc(c.SPEED_SET, self._speed),
            c.POS_ACT.addr: enc(c.POS_ACT, [round(2000 - 2 * x.angle) for x in d]),
            c.ANGLE_ACT.addr: enc(c.ANGLE_ACT, [round(x.angle) for x in d]),
            c.FORCE_ACT.addr: enc(c.FORCE_ACT, [round(x.force_g) for x in d]),
            c.CURRENT.addr: enc(c.CURRENT, [min(1000, round(x.force_g / 2)) for x in d]),
            c.ERROR.addr: bytes(x.error for x in d),
            c.STATUS.addr: bytes(x.status for x in d),
            c.TEMP.addr: bytes(self._temp),
        }

    def _read_bytes(self, addr: int, n: int) -> bytes | None:
        if addr + n > len(self._mem):
            return None
        view = bytearray(self._mem[addr : addr + n])
        # Overlay the live register groups the read overlaps.
        for gaddr, gbytes in self._group_bytes().items():
            lo, hi = max(addr, gaddr), min(addr + n, gaddr + len(gbytes))
            if lo < hi:
                view[lo - addr : hi - addr] = gbytes[lo - gaddr : hi - gaddr]
        return bytes(view)

    def _write_bytes(self, addr: int, data: bytes, now_s: float) -> bool:
        groups = {c.ANGLE_SET.addr: c.ANGLE_SET, c.FORCE_SET.addr: c.FORCE_SET, c.SPEED_SET.addr: c.SPEED_SET}
        reg = groups.get(addr)
        if reg is not None:
            if len(data) != reg.nbytes:
                return False
            values = c.decode_values(reg, data)
            target = {
                c.ANGLE_SET.addr: self._angle_set,
                c.FORCE_SET.addr: self._force_set,
                c.SPEED_SET.addr: self._speed,
            }[addr]
            for i, v in enumerate(values):
                if v == c.ANGLE_KEEP:
                    continue
                target[i] = max(0, min(1000, v))
            if addr == c.ANGLE_SET.addr:
                self.stats.angle_writes += 1
            self._step(0.0)  # STATUS reflects the new command at once
            self.stats.write_log.append((now_s, reg.name, tuple(values)))
            del self.stats.write_log[:-200]
            return True
        if addr == c.CLEAR_ERROR.addr:
            if data[:1] == b"\x01":
                for d in self._dofs:
                    d.error &= c.ERR_OVER_TEMP
            return True
        if addr + len(data) > len(self._mem) or addr < 1000:
            return False
        self._mem[addr : addr + len(data)] = data
        if addr == c.HAND_ID.addr:
            self.hand_id = data[0]
        return True


def _check_params(hand_id, baud, ack_payload, baud_register, processing_s, temperature_c) -> None:
    """The twin's constructor checks (a bad value names the parameter and what is allowed)."""
    if isinstance(hand_id, bool) or not isinstance(hand_id, int) or not 1 <= hand_id <= 254:
        raise ConfigError(f"hand_id: {hand_id!r} is out of range (allowed: 1..254)")
    if baud not in c.BAUD_CODES.values():
        raise ConfigError(f"baud: {baud!r} is not one the RH56 supports ({', '.join(map(str, c.BAUD_CODES.values()))})")
    if len(bytes(ack_payload)) > 0xFF - 3:
        raise ConfigError(f"ack_payload: {len(bytes(ack_payload))} bytes do not fit one frame (allowed: 0..252)")
    if baud_register not in (1001, 1002):
        raise ConfigError(f"baud_register: {baud_register!r} must be 1001 or 1002")
    if not (isinstance(processing_s, (int, float)) and 0.0 <= processing_s <= 1.0):
        raise ConfigError(f"processing_s: {processing_s!r} is out of range (allowed: 0..1 s)")
    if isinstance(temperature_c, bool) or not isinstance(temperature_c, int) or not 0 <= temperature_c <= 100:
        raise ConfigError(f"temperature_c: {temperature_c!r} is out of range (allowed: 0..100 C)")
