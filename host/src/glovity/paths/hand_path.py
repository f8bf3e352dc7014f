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
  driver to 0..1000); the first command is ramped by the bus (``bus.ramp_s``);
- a stale glove (no frame for ``glove_stale_s``) or a lost/stale hand (no
  force reading for ``hand_stale_s``, or too many failed transactions) turns
  every ERM off; the glove firmware's own watchdog is the backstop if the
  host dies. With a stale glove the hand holds its last command;
- ERROR bits on the hand make the bus hold the last safe command (see
  `glovity.devices.rh56.driver.HandBus`);
- `stop()` (also on error and Ctrl-C via the context manager) turns the ERMs
  off and stops the bus; the hand keeps its last position (opening it could
  drop what it holds).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from glovity.devices.rh56.driver import HandBus, HandBusConfig
from glovity.errors import ConfigError, GlovityError
from glovity.paths.haptics import OFF, HapticsConfig, rh56_forces_to_erm
from glovity.paths.retarget import Retargeter

log = logging.getLogger(__name__)


@dataclass
class HandPathConfig:
    profile: str = "rh56_right"  # bundled hand profile name or a .json path
    cutoff_hz: float = 10.0  # retargeting low-pass cutoff
    haptics_rate_hz: float = 60.0  # ERM updates sent to the glove (>= 50)
    glove_stale_s: float = 0.1  # no glove frame for this long: ERMs off
    hand_stale_s: float = 0.2  # no RH56 force reading for this long: ERMs off
    speed: int | None = 1000  # SPEED_SET written at start (None: leave the hand's)
    force_threshold_g: int | None = None  # FORCE_SET written at start (None: leave the hand's)
    haptics: HapticsConfig = field(default_factory=HapticsConfig)
    bus: HandBusConfig = field(default_factory=HandBusConfig)

    def validate(self) -> None:
        if self.haptics_rate_hz < 50.0 or self.haptics_rate_hz > 1000.0:
            raise ConfigError(f"haptics_rate_hz: {self.haptics_rate_hz} out of 50..1000")
        if self.glove_stale_s <= 0 or self.hand_stale_s <= 0:
            raise ConfigError("glove_stale_s/hand_stale_s: must be > 0")
        if self.cutoff_hz <= 0:
            raise ConfigError("cutoff_hz: must be > 0")
        for name in ("haptics", "bus"):
            try:
                getattr(self, name).validate()
            except ConfigError as exc:
                raise ConfigError(f"{name}.{exc}") from exc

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

    # -- lifecycle ----------------------------------------------------------------
    def start(self) -> None:
        if self._running:
            return
        self.bus.start()
        hand = self.bus.hand
        if self.config.speed is not None:
            hand.set_speed(self.config.speed)
        if self.config.force_threshold_g is not None:
            hand.set_force_threshold(self.config.force_threshold_g)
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
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._send(OFF)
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
    def duty_now(self, now_s: float | None = None) -> tuple[float, ...]:
        """ERM duties to send now: from the newest forces, or all off if glove or hand is stale."""
        now = time.monotonic() if now_s is None else now_s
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
            self._send(self.duty_now())
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:
                nxt = time.monotonic()  # fell behind: do not burst
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    # -- view ---------------------------------------------------------------------
    def status(self) -> dict:
        fb = self.bus.feedback()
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
            "glove_frames": self.glove_frames,
            "haptics_hz": round(self.haptics_sent / elapsed, 1) if elapsed else 0.0,
            "haptics_errors": self.haptics_errors,
            **{f"bus_{k}": v for k, v in self.bus.stats.items()},
        }
