"""Runtime of the dexterous hand path: glove -> retarget -> RH56, and RH56 force -> glove ERMs.

Threads:
- the GloveLink reader thread calls `HandPath._on_glove` for every frame:
  retarget (a few microseconds) and hand the six values to the `HandBus`,
  with the frame's arrival and device sampling times; when the bus is idle
  the write happens right there on the reader thread (about 2.5 ms with the
  ack), otherwise the bus thread writes it next (and it places its reads
  between frames predicted from the glove's clock);
- the `HandBus` thread owns the RS-485 line (write every cycle, interleaved reads);
- the haptics thread sends ERM duties to the glove at ``haptics_rate_hz``
  (>= 50 Hz) from the newest RH56 force reading.

Safety:
- every hand command is clamped to the profile range (and again by the
  driver to 0..1000); the first command is ramped by the bus (``bus.ramp_s``),
  and so is the first after the hand came back;
- the hand path's safe state: the hand holds its last safe command and every
  ERM is off. It is entered while the hand's health is not OK (a failed
  transaction, the port lost, ERROR bits: see `glovity.devices.rh56.bus`): a
  health change wakes the haptics thread, which sends all-off at once, so the
  ERMs are off within a few ms of the fault being seen. A stale glove (no frame
  for ``glove_stale_s``) or no RH56 force reading for ``hand_stale_s`` also
  turns the ERMs off; the glove firmware's own 200 ms watchdog is the backstop
  if the host dies. Nothing else (the glove link, other paths) is touched;
- SPEED_SET and FORCE_SET are written at start and again whenever the hand
  comes back (a power-cycled hand forgets them);
- `stop()` (also on error and Ctrl-C via the context manager) turns the ERMs
  off and stops the bus; the hand keeps its last position (opening it could
  drop what it holds). `final_health` keeps how the hand ended (read it after
  stop: a hand lost and not recovered makes `glovity hand run` exit 1).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from glovity.config import bounded, check_fields
from glovity.devices.health import HealthSnapshot, LinkState
from glovity.devices.rh56.bus import HandBus, HandBusConfig
from glovity.errors import ConfigError, GlovityError
from glovity.paths.haptics import OFF, HapticsConfig, rh56_forces_to_erm
from glovity.paths.retarget import Retargeter

log = logging.getLogger(__name__)


@dataclass
class HandPathConfig:
    profile: str = "rh56_right"  # bundled hand profile name or a .json path
    cutoff_hz: float = bounded(10.0, 0.5, 100.0, "Hz")  # retargeting low-pass cutoff
    haptics_rate_hz: float = bounded(60.0, 50.0, 1000.0, "Hz")  # ERM updates sent to the glove
    glove_stale_s: float = bounded(0.1, 0.01, 1.0, "s")  # no glove frame for this long: ERMs off
    hand_stale_s: float = bounded(0.2, 0.02, 1.0, "s")  # no RH56 force reading for this long: ERMs off
    speed: int | None = bounded(1000, 1, 1000)  # SPEED_SET written at start (None: leave the hand's)
    # FORCE_SET written at start (None: leave the hand's). The hand keeps it, so a bad value
    # would outlive this run: it is refused, never clamped.
    force_threshold_g: int | None = bounded(None, 1, 1000, "g")
    haptics: HapticsConfig = field(default_factory=HapticsConfig)
    bus: HandBusConfig = field(default_factory=HandBusConfig)

    def validate(self) -> None:
        check_fields(self)
        for name in ("haptics", "bus"):
            try:
                getattr(self, name).validate()
            except ConfigError as exc:
                raise ConfigError(f"{name}.{exc}") from exc
        if self.force_threshold_g is not None and self.force_threshold_g <= self.haptics.dead_zone_g:
            raise ConfigError(
                f"force_threshold_g: {self.force_threshold_g} g is not above haptics.dead_zone_g "
                f"({self.haptics.dead_zone_g:g} g): the fingers would stop before any force reaches the ERMs "
                f"(allowed: {self.haptics.dead_zone_g:g} < force_threshold_g <= 1000 g, or null)"
            )

    def __post_init__(self) -> None:
        self.validate()


class HandPath:
    """Wires a GloveLink (or anything with its interface) to a HandBus."""

    def __init__(self, glove, bus: HandBus, retargeter: Retargeter, config: HandPathConfig | None = None):
        self.glove = glove
        self.bus = bus
        self.retargeter = retargeter
        self.config = config or HandPathConfig()
        self.config.validate()
        self._running = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listening = False
        self.last_command: tuple[int, ...] | None = None
        self.last_duty: tuple[float, ...] = OFF
        self.glove_frames = 0
        # optional observers (the recorder): (t_s, hand angles) per command, (t_s, ERM duty) per send
        self.on_command: Callable[[float, tuple], None] | None = None
        self.on_haptics: Callable[[float, tuple], None] | None = None
        self.haptics_sent = 0
        self.haptics_errors = 0
        self._t_start: float | None = None
        self._wake = threading.Event()  # a health change: re-evaluate the duty now
        # compute + send of a duty is atomic against the health listener's all-off, so a duty
        # computed just before a fault cannot be sent after the all-off
        self._send_lock = threading.Lock()
        self._health = bus.health
        self.bus.add_setup(self._write_settings)
        self.final_health: HealthSnapshot | None = None
        # When the ERMs were last sent off because the hand's health left OK: (health since_s, sent at)
        self.last_safe: tuple[float, float] | None = None
        self._unsafe_since: float | None = None

    # -- lifecycle ----------------------------------------------------------------
    def _write_settings(self, hand) -> None:
        """Run by the bus at start and after every reconnect."""
        if self.config.speed is not None:
            hand.set_speed(self.config.speed)
        if self.config.force_threshold_g is not None:
            hand.set_force_threshold(self.config.force_threshold_g)

    def start(self) -> None:
        if self._running:
            return
        self.final_health = None
        self._unsafe_since = None
        self._health.add_listener(self._on_health)
        try:
            self.bus.start()
        except BaseException:
            self._health.remove_listener(self._on_health)
            raise
        self._running = True
        self._t_start = time.monotonic()
        if not self._listening:
            self.glove.add_listener(self._on_glove)
            self._listening = True
        self._stop.clear()
        self._thread = threading.Thread(target=self._haptics_loop, name="hand-haptics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running = False
        remove = getattr(self.glove, "remove_listener", None)
        if self._listening and remove is not None:
            remove(self._on_glove)
            self._listening = False
        self._health.remove_listener(self._on_health)
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._send_lock:
            self._send(OFF)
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

    # -- glove -> hand ----------------------------------------------------------
    def _on_glove(self, state) -> None:
        if not self._running:
            return
        angles = self.retargeter.update(state)
        self.last_command = angles
        self.glove_frames += 1
        t_cmd = time.monotonic()
        self.bus.command(angles, state.t_host_s, state.t_device_s)
        if self.on_command is not None:
            self.on_command(t_cmd, angles)

    # -- hand -> glove -----------------------------------------------------------
    def _on_health(self, snap: HealthSnapshot) -> None:
        # On the thread that saw the fault (the bus thread, or the glove reader when its write
        # failed): send all-off right here rather than wait for the haptics thread to be scheduled.
        if not self._running:
            return
        with self._send_lock:
            if snap.state is not LinkState.OK:
                self._send(OFF)
            self._note_safe(snap)  # also on OK: the next fault is a new episode at once
        self._wake.set()

    def _note_safe(self, snap: HealthSnapshot) -> None:
        """Remember when the first all-off of a not-OK episode went out (called under _send_lock)."""
        if snap.state is LinkState.OK:
            self._unsafe_since = None
        elif self._unsafe_since is None and self.last_duty == OFF:
            self._unsafe_since = snap.since_s
            self.last_safe = (snap.since_s, time.monotonic())

    def duty_now(self, now_s: float | None = None) -> tuple[float, ...]:
        """ERM duties to send now: from the newest forces, or all off if the glove is stale or
        the hand is not OK (or its forces are older than ``hand_stale_s``)."""
        now = time.monotonic() if now_s is None else now_s
        if self._health.state is not LinkState.OK:
            return OFF
        if self.glove.is_stale(now, self.config.glove_stale_s):
            return OFF
        fb = self.bus.feedback()
        if fb.lost or fb.forces_g is None or fb.t_forces_s is None:
            return OFF
        if now - fb.t_forces_s > self.config.hand_stale_s:
            return OFF
        return rh56_forces_to_erm(fb.forces_g, self.config.haptics)

    def _send(self, duty) -> None:
        try:
            self.glove.send_haptics(duty)
        except (GlovityError, OSError) as exc:
            self.haptics_errors += 1
            log.warning("could not send haptics to the glove: %s", exc)
            return
        self.last_duty = tuple(duty)
        self.haptics_sent += 1
        if self.on_haptics is not None:
            self.on_haptics(time.monotonic(), self.last_duty)

    def _haptics_loop(self) -> None:
        period = 1.0 / self.config.haptics_rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            self._wake.clear()
            with self._send_lock:
                snap = self._health.snapshot()
                self._send(self.duty_now())
                self._note_safe(snap)
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:
                nxt = time.monotonic()  # fell behind: do not burst
                delay = 0.0
            self._wake.wait(max(0.0, delay))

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
        elapsed = time.monotonic() - self._t_start if self._t_start else 0.0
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
            "haptics_hz": round(self.haptics_sent / elapsed, 1) if elapsed else 0.0,
            "haptics_errors": self.haptics_errors,
            **{f"bus_{k}": v for k, v in self.bus.stats.items()},
        }
