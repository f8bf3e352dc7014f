"""The two dexterous-hand paths at run time: glove -> RH56, and RH56 forces -> glove ERMs.

Both are event-driven and never wait on each other:

- **hand** (`GloveHandPath`): the GloveLink reader thread calls it for every STATE frame: retarget
  (pure, `paths.retarget`; a few microseconds) and hand the six values to the `HandBus` with the
  frame's arrival and device times. When the bus is idle the write happens right there on the
  reader thread (no thread hand-off), else the bus thread writes it next. Latency: the frame's
  arrival (`t_host_s`) -> the ANGLE_SET bytes handed to the port (the bus's write listener).
- **haptics** (`HapticsPath`): the HandBus thread calls it after every good FORCE_ACT read: the
  haptics mapping (pure, `paths.hand_path.haptics_duty`) and one HAPTICS write to the glove.
  Latency: the force reading's time -> the HAPTICS bytes written.

Safety (the rows `hand` and `haptics` of `runtime.safety.POLICIES`), each path on its own
watchdog thread (`Watchdog`), woken at once by the devices' health listeners:

- hand: glove stale (no frame for `glove_stale_s`) or not OK, or the RH56 not OK -> the hand holds
  its last command (no new command; the bus repeats the last one written, and an RH56 fault holds
  the last safe one). The next fresh frame with both OK resumes it, ramped from where the hand is
  (`bus.ramp_s`) when the glove was the cause. The first command is ramped by the bus.
- haptics: the RH56 not OK (all-off sent from the health listener on the thread that saw the fault),
  no force reading for `hand_stale_s`, the glove stale or not OK -> every ERM off; the glove
  firmware's 200 ms ERM watchdog is the backstop if the host dies. The next fresh reading resumes it.
- SPEED_SET and FORCE_SET are written at start and again whenever the hand comes back.
- `stop()` turns the ERMs off (sent last) and stops the bus; the hand keeps its last position
  (opening it could drop what it holds). `final_health` keeps how the hand ended.

`HandPath` runs both on one glove and one bus (what `glovity hand run` and the teleop runtime use);
its API (status(), health(), summary(), final_health, last_duty, last_safe, on_command, on_haptics)
is the one `glovity hand run`, the recorder's taps and the tests read.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from glovity.devices.health import HealthSnapshot, LinkState
from glovity.devices.rh56.bus import HandBus
from glovity.errors import GlovityError
from glovity.paths.haptics import OFF
from glovity.paths.hand_path import HandPathConfig, haptics_duty
from glovity.paths.stale import is_stale
from glovity.paths.retarget import Retargeter
from glovity.runtime.clock import PathMeter, now
from glovity.runtime.safety import POLICIES, PathSafety, Watchdog

log = logging.getLogger(__name__)

WATCHDOG_PERIOD_S = 0.01  # the hand path's staleness check (its budget is glove_stale_s)
# How long a failed ERM all-off waits for the glove link to say whether its port is gone (then the glove's
# own 200 ms ERM watchdog is the backstop: "unreachable") before it is reported as a failed safe action.
LOST_VERDICT_S = 0.2


def _health_of(dev):
    h = getattr(dev, "health", None)
    return h if h is not None and hasattr(h, "snapshot") else None


def _ok(dev) -> bool:
    h = _health_of(dev)
    return h is None or h.state is LinkState.OK


def _not_ok(name: str, dev) -> list[tuple[str, str]]:
    h = _health_of(dev)
    if h is None:
        return []
    snap = h.snapshot()
    return [] if snap.state is LinkState.OK else [(name, snap.message or f"{name} {snap.state.value}")]


class GloveHandPath:
    """glove -> retarget -> RH56, on the glove reader thread."""

    name = "hand"

    def __init__(self, glove, bus: HandBus, retargeter: Retargeter, config: HandPathConfig) -> None:
        self.glove = glove
        self.bus = bus
        self.retargeter = retargeter
        self.config = config
        self.policy = POLICIES["hand"]
        self.safety = PathSafety(self.policy)
        self.meter = PathMeter("hand")
        self.last_command: tuple[int, ...] | None = None
        self.glove_frames = 0
        self.superseded = 0  # glove frames not commanded: a newer one came in the same read
        self.on_command: Callable[[float, tuple], None] | None = None
        self._last_frame_t: float | None = None
        self._running = False
        self._lock = threading.Lock()
        self._watchdog = Watchdog("hand", WATCHDOG_PERIOD_S, self.check)

    def start(self) -> None:
        if self._running:
            return
        self._running = True
        self.bus.add_write_listener(self._on_written)
        for dev in (self.glove, self.bus):
            h = _health_of(dev)
            if h is not None:
                h.add_listener(self._watchdog.wake)
        self.glove.add_listener(self._on_glove)
        self._watchdog.start()

    def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        remove = getattr(self.glove, "remove_listener", None)
        if remove is not None:
            remove(self._on_glove)
        for dev in (self.glove, self.bus):
            h = _health_of(dev)
            if h is not None:
                h.remove_listener(self._watchdog.wake)
        self._watchdog.stop()
        self.bus.remove_write_listener(self._on_written)

    # -- the event -----------------------------------------------------------------------------
    def _reasons(self, t: float) -> list[tuple[str, str]]:
        out = _not_ok("glove", self.glove)
        if not out and is_stale(self._last_frame_t, t, self.config.glove_stale_s):
            ms = "no" if self._last_frame_t is None else f"{1000 * (t - self._last_frame_t):.0f} ms without a"
            out.append(("glove", f"glove stale ({ms} STATE frame)"))
        out += _not_ok("rh56", self.bus)
        return out

    def _on_glove(self, state) -> None:
        if not self._running:
            return
        t_in = state.t_host_s
        self.meter.note_input(t_in)
        try:
            angles = self.retargeter.update(state)
            with self._lock:
                self._last_frame_t = t_in
                if self.safety.safe and not self._reasons(now()):
                    ev = self.safety.current
                    self.safety.leave()
                    if ev is not None and "glove" in ev["devices"]:
                        self.bus.restart_ramp()  # the hand moves from where it is, never with a jump
            self.glove_frames += 1
            if getattr(state, "superseded", False):
                # a newer frame of the same read follows at once: commanding this one would only hold the
                # bus (a write and its ack) in front of it
                self.superseded += 1
                self.meter.note_skipped()
                return
            self.last_command = angles
            t_cmd = now()
            self.bus.command(angles, t_in, state.t_device_s)
            if self.on_command is not None:
                self.on_command(t_cmd, angles)
        except Exception:  # never let the glove reader die: the hand holds, the watchdog reports
            self.meter.note_error()
            log.exception("hand path: cycle failed")

    def _on_written(self, src_t: float | None, tx_t: float, written) -> None:
        if src_t is not None:
            self.meter.note_output(src_t, tx_t)

    # -- safety ----------------------------------------------------------------------------------
    def check(self, t: float) -> bool:
        """Enter the safe state when a reason holds (the watchdog calls this); returns whether safe."""
        if not self._running:
            return self.safety.safe
        with self._lock:
            reasons = self._reasons(t)
            if not reasons:
                return self.safety.safe  # leaving waits for a fresh frame (_on_glove)
            devices = {d for d, _ in reasons}
            t_fault = t
            if "glove" in devices and self._last_frame_t is not None:
                t_fault = min(t_fault, self._last_frame_t + 0.0)
            h = _health_of(self.bus)
            if "rh56" in devices and h is not None:
                t_fault = min(t_fault, h.snapshot().since_s)
            ev = self.safety.enter(reasons, t_fault, t)
        if ev is not None:
            # The safe state is the absence of new commands: no new command reaches the bus from now on
            # while a reason holds; an RH56 that is not OK holds on its own (the bus repeats the last safe
            # command, or nothing can be written while it is lost).
            lost = _health_of(self.bus) is not None and self.bus.health.state is LinkState.LOST
            self.safety.acted(now(), "unreachable (RH56 lost)" if lost else "hold")
            log.warning("hand path: safe state (the hand holds): %s", ev["reason"])
        return True

    def status(self) -> dict:
        return {
            **self.meter.snapshot(),
            **self.safety.snapshot(),
            "glove_frames": self.glove_frames,
            "superseded": self.superseded,
        }


class HapticsPath:
    """RH56 forces -> glove ERMs, on the HandBus thread."""

    name = "haptics"

    def __init__(self, glove, bus: HandBus, config: HandPathConfig) -> None:
        self.glove = glove
        self.bus = bus
        self.config = config
        self.policy = POLICIES["haptics"]
        self.safety = PathSafety(self.policy)
        self.meter = PathMeter("haptics")
        self.last_duty: tuple[float, ...] = OFF
        self.haptics_sent = 0
        self.haptics_errors = 0
        self.on_haptics: Callable[[float, tuple], None] | None = None
        # When the ERMs were last sent off because the hand's health left OK: (health since_s, sent at)
        self.last_safe: tuple[float, float] | None = None
        self._unsafe_since: float | None = None
        self._running = False
        self._t_start: float | None = None
        # compute + send of a duty is atomic against the safe all-off, so a duty computed just before a
        # fault cannot be sent after the all-off
        self._send_lock = threading.Lock()
        self._watchdog = Watchdog("haptics", 1.0 / config.haptics_rate_hz, self.check)

    def start(self) -> None:
        if self._running:
            return
        self._unsafe_since = None
        self._t_start = now()
        with self._send_lock:
            self._running = True
        h = _health_of(self.bus)
        if h is not None:
            h.add_listener(self._on_hand_health)
        g = _health_of(self.glove)
        if g is not None:
            g.add_listener(self._watchdog.wake)
        self.bus.add_listener(self._on_forces)
        self._watchdog.start()

    def stop(self) -> None:
        """Detach, then send all-off last."""
        self.bus.remove_listener(self._on_forces)
        h = _health_of(self.bus)
        if h is not None:
            h.remove_listener(self._on_hand_health)
        g = _health_of(self.glove)
        if g is not None:
            g.remove_listener(self._watchdog.wake)
        self._watchdog.stop()
        with self._send_lock:
            was_running, self._running = self._running, False
            if was_running or self.last_duty != OFF:
                self._send(OFF, None)

    # -- the event -------------------------------------------------------------------------------
    def _glove_fresh(self, t: float) -> bool:
        return _ok(self.glove) and not self.glove.is_stale(t, self.config.glove_stale_s)

    def duty_now(self, t_now_s: float | None = None) -> tuple[float, ...]:
        """ERM duties to send now: from the newest forces, or all off when a safety reason holds."""
        t = now() if t_now_s is None else t_now_s
        fb = self.bus.feedback()
        return haptics_duty(
            t, None if fb.lost else fb.forces_g, fb.t_forces_s, self.config, _ok(self.bus), self._glove_fresh(t)
        )[0]

    def _on_forces(self, fb) -> None:
        t_in = fb.t_forces_s
        if t_in is None:
            return
        self.meter.note_input(t_in)
        try:
            with self._send_lock:
                if not self._running:
                    return
                t = now()
                duty, why = haptics_duty(
                    t, None if fb.lost else fb.forces_g, t_in, self.config, _ok(self.bus), self._glove_fresh(t)
                )
                if why:
                    self._go_safe(t, [("rh56" if "RH56" in why else "glove", why)])
                    return
                if self.safety.safe:
                    self.safety.leave(t)
                t_out = self._send(duty, t_in)
            if t_out is not None and self.on_haptics is not None:
                self.on_haptics(t_out, self.last_duty)
        except Exception:
            self.meter.note_error()
            log.exception("haptics path: cycle failed")

    def _send(self, duty, t_in: float | None) -> float | None:
        """One HAPTICS write (caller holds _send_lock); returns when its bytes went out, None on failure."""
        try:
            self.glove.send_haptics(duty)
        except (GlovityError, OSError) as exc:
            self.haptics_errors += 1
            log.warning("could not send haptics to the glove: %s", exc)
            return None
        t_out = now()
        self.last_duty = tuple(duty)
        self.haptics_sent += 1
        if t_in is not None:
            self.meter.note_output(t_in, t_out)
        return t_out

    # -- safety ----------------------------------------------------------------------------------
    def _reasons(self, t: float) -> list[tuple[str, str]]:
        out = _not_ok("rh56", self.bus)
        if not out:
            fb = self.bus.feedback()
            if fb.lost or is_stale(fb.t_forces_s, t, self.config.hand_stale_s):
                out.append(("rh56", f"no RH56 force reading for {self.config.hand_stale_s:g} s"))
        out += _not_ok("glove", self.glove)
        if not any(d == "glove" for d, _ in out) and self.glove.is_stale(t, self.config.glove_stale_s):
            out.append(("glove", f"glove stale (no STATE frame for {self.config.glove_stale_s:g} s)"))
        return out

    def _go_safe(self, t: float, reasons: list[tuple[str, str]]) -> None:
        """Enter the safe state (caller holds _send_lock) and make sure the ERMs are off."""
        t_fault = t
        fb = self.bus.feedback()
        if fb.t_forces_s is not None and any("force reading" in m for _, m in reasons):
            t_fault = min(t_fault, fb.t_forces_s)
        h = _health_of(self.bus)
        if h is not None and h.state is not LinkState.OK:
            t_fault = min(t_fault, h.snapshot().since_s)
        ev = self.safety.enter(reasons, t_fault, t)
        if ev is not None:
            log.warning("haptics path: safe state (ERMs off): %s", ev["reason"])
        if ev is not None or self.last_duty != OFF:
            t_out = self._send(OFF, None)
            if t_out is None:
                g = _health_of(self.glove)
                # a write that failed because the port vanished (unplugged) is seen by the glove's reader
                # a moment later: wait for its verdict (bounded) before calling the all-off failed
                deadline = now() + LOST_VERDICT_S
                while g is not None and g.state is not LinkState.LOST and now() < deadline:
                    time.sleep(0.005)
                if g is not None and g.state is LinkState.LOST:
                    # the glove is gone: nothing can be sent; its firmware turns the ERMs off by itself
                    # 200 ms after the last HAPTICS command (the backstop)
                    self.safety.mark("unreachable (glove lost)", ev)
                else:
                    self.safety.action_failed(
                        f"glove on {getattr(self.glove, 'port', '?')}: the ERM all-off could not be sent", ev
                    )
            else:
                self.safety.acted(t_out, "sent", ev)
                if self.on_haptics is not None:
                    self.on_haptics(t_out, OFF)

    def _on_hand_health(self, snap: HealthSnapshot) -> None:
        # On the thread that saw the fault (the bus thread, or the glove reader when its write failed):
        # send all-off right here rather than wait for the watchdog thread to be scheduled.
        with self._send_lock:
            if not self._running:
                return
            if snap.state is not LinkState.OK:
                self._go_safe(now(), [("rh56", snap.message or f"RH56 {snap.state.value}")])
            self._note_safe(snap)
        self._watchdog.wake()

    def _note_safe(self, snap: HealthSnapshot) -> None:
        """Remember when the first all-off of a not-OK episode of the hand went out (under _send_lock)."""
        if snap.state is LinkState.OK:
            self._unsafe_since = None
        elif self._unsafe_since is None and self.last_duty == OFF:
            self._unsafe_since = snap.since_s
            self.last_safe = (snap.since_s, now())

    def check(self, t: float) -> bool:
        with self._send_lock:
            if not self._running:
                return self.safety.safe
            reasons = self._reasons(t)
            if reasons:
                self._go_safe(t, reasons)
            h = _health_of(self.bus)
            if h is not None:
                self._note_safe(h.snapshot())
            return self.safety.safe

    def status(self) -> dict:
        elapsed = now() - self._t_start if self._t_start else 0.0
        return {
            **self.meter.snapshot(),
            **self.safety.snapshot(),
            "erm_duty": [round(d, 3) for d in self.last_duty],
            "haptics_sent": self.haptics_sent,
            "haptics_hz": round(self.haptics_sent / elapsed, 1) if elapsed else 0.0,
            "haptics_errors": self.haptics_errors,
        }


class HandPath:
    """Both hand paths on one glove (a GloveLink or anything with its interface) and one HandBus."""

    def __init__(
        self,
        glove,
        bus: HandBus,
        retargeter: Retargeter,
        config: HandPathConfig | None = None,
        run_hand: bool = True,
        run_haptics: bool = True,
    ):
        self.glove = glove
        self.run_hand, self.run_haptics = run_hand, run_haptics
        self.bus = bus
        self.retargeter = retargeter
        self.config = config or HandPathConfig()
        self.config.validate()
        self.hand = GloveHandPath(glove, bus, retargeter, self.config)
        self.haptics = HapticsPath(glove, bus, self.config)
        self._health = bus.health
        self.bus.add_setup(self._write_settings)
        self.final_health: HealthSnapshot | None = None
        self._running = False

    # what the recorder's taps and the CLI read and chain
    @property
    def on_command(self):
        return self.hand.on_command

    @on_command.setter
    def on_command(self, fn) -> None:
        self.hand.on_command = fn

    @property
    def on_haptics(self):
        return self.haptics.on_haptics

    @on_haptics.setter
    def on_haptics(self, fn) -> None:
        self.haptics.on_haptics = fn

    last_command = property(lambda self: self.hand.last_command)
    glove_frames = property(lambda self: self.hand.glove_frames)
    last_duty = property(lambda self: self.haptics.last_duty)
    haptics_sent = property(lambda self: self.haptics.haptics_sent)
    haptics_errors = property(lambda self: self.haptics.haptics_errors)

    @property
    def last_safe(self) -> tuple[float, float] | None:
        return self.haptics.last_safe

    @last_safe.setter
    def last_safe(self, value) -> None:
        self.haptics.last_safe = value

    # -- lifecycle ----------------------------------------------------------------
    def _write_settings(self, hand) -> None:
        """Run by the bus at start and after every reconnect (a power-cycled hand forgets them)."""
        if self.config.speed is not None:
            hand.set_speed(self.config.speed)
        if self.config.force_threshold_g is not None:
            hand.set_force_threshold(self.config.force_threshold_g)

    def start(self) -> None:
        if self._running:
            return
        self.final_health = None
        self.bus.start()  # ramps the first command from the measured angles
        self._running = True
        if self.run_haptics:
            self.haptics.start()
        if self.run_hand:
            self.hand.start()

    def stop(self) -> None:
        """ERMs off (sent last by the haptics path), the glove path detached, then the bus stops."""
        self._running = False
        self.hand.stop()
        self.haptics.stop()
        if self.final_health is None:
            self.final_health = self._health.snapshot()  # before close() turns it CLOSED
        self.bus.stop()

    def __enter__(self) -> HandPath:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def duty_now(self, now_s: float | None = None) -> tuple[float, ...]:
        return self.haptics.duty_now(now_s)

    # -- view ---------------------------------------------------------------------
    def health(self) -> HealthSnapshot:
        """The hand's health now (after stop(): as it was when the path stopped)."""
        return self.final_health or self._health.snapshot()

    def summary(self) -> str:
        """One line on how the hand fared: lost/recovered counts, and whether it ended lost."""
        h = self.health()
        if h.unrecovered:
            what = "LOST" if h.state is LinkState.LOST else "in FAULT"
            return f"hand {what} at the end and not recovered: {h.message}"
        if h.losses or h.faults or h.stale_events:
            rec = self.bus.stats.get("last_recovery_s")
            return (
                f"hand ok at the end; lost {h.losses} time(s), recovered {h.recoveries} time(s)"
                + (f" (last after {rec:.2f} s)" if rec is not None else "")
                + f", {h.stale_events} failed-transaction episode(s), {h.faults} fault(s); last problem: "
                f"{h.last_problem}"
            )
        return "hand ok throughout"

    def status(self) -> dict:
        fb = self.bus.feedback()
        h = self.health()
        hap = self.haptics.status()
        return {
            "command": self.last_command,
            "commanded": fb.commanded,
            "angles": fb.angles,
            "forces_g": fb.forces_g,
            "status": fb.status,
            "error": fb.error,
            "erm_duty": tuple(round(d, 3) for d in self.last_duty),
            "holding": fb.holding,
            "hand_lost": fb.lost,
            "fault": fb.fault,
            "hand_health": h.state.value,
            "hand_losses": h.losses,
            "hand_recoveries": h.recoveries,
            "hand_last_problem": h.last_problem,
            "glove_frames": self.glove_frames,
            "haptics_hz": hap["haptics_hz"],
            "haptics_errors": self.haptics_errors,
            "paths": {"hand": self.hand.status(), "haptics": hap},
            **{f"bus_{k}": v for k, v in self.bus.stats.items()},
        }
