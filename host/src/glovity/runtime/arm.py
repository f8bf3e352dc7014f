"""The arm path at run time: wrist tracker -> (pure) arm path -> the UR5e driver, and the FT300's
compensated wrench -> the force stop.

Event-driven by the pose source's listener: each pose is handled on the source's reader thread the
moment it arrives: the clutch (the sample's `clutch` field where the source has one: false -> true
is a re-engage, `URDriver.resume()` then `ArmPath.engage()` on the next pose the arm is ready; true
-> false disengages), then `ArmPath.step` (clutch, alignment, scaling, low-pass, limits, IK: pure,
`paths/arm.py`) and `URDriver.set_target_q`. Latency: the pose's arrival (`PoseSample.t_s`) -> the
joint target handed to the driver's servo process (its socket). The driver's servo process renders
the targets at 500 Hz (its own clock: `devices/arm/driver_proc.py`).

`note_force(wrench, t_s)` (the FT300 reader thread, every valid frame, compensated by the rig's
tare) runs the path's force limit and the driver's force guard: over the limit the driver freezes
the command within one servo period and the path stays stopped until a re-engage.

Safety (row `arm` of `runtime.safety.POLICIES`), on the path's watchdog thread: the tracker stale
(no valid pose for `tracker_stale_s`) or the UR not OK (lost, protective or emergency stop) -> the
arm holds: `URDriver.hold(reason)` (the servo process freezes the command) and the path
disengages. Fresh poses alone do not move it again: a re-engage (the clutch pressed again, or
`engage()`, the dashboard's key) does, from where the arm is (`URDriver.resume()` first).
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from glovity.devices.health import Health, LinkState
from glovity.paths.stale import is_stale
from glovity.runtime.clock import PathMeter, now
from glovity.runtime.safety import POLICIES, PathSafety, Watchdog

log = logging.getLogger(__name__)

WATCHDOG_PERIOD_S = 0.01


class ArmTeleopPath:
    """One pose source to one URDriver through one `paths.arm.ArmPath`."""

    name = "arm"

    def __init__(self, tracker, driver, path, tracker_name: str = "tracker") -> None:
        self.tracker = tracker
        self.driver = driver
        self.path = path
        self.policy = POLICIES["arm"]
        self.safety = PathSafety(self.policy)
        self.meter = PathMeter("arm")
        # pose sources have no health of their own: the runtime keeps one from their staleness
        self.tracker_health = Health("tracker", tracker_name)
        self._lock = threading.Lock()
        self._running = False
        self._clutch: bool | None = None
        self._want_engage = False
        self._last_pose_t: float | None = None
        self.events: list[tuple[float, str]] = []  # clutch and engage events (t_s, what)
        self.last_command = None  # paths.arm.ArmCommand
        self.last_error: str = ""
        self.step_errors = 0
        self.force_stops = 0
        self._watchdog = Watchdog("arm", WATCHDOG_PERIOD_S, self.check)

    def start(self) -> None:
        if self._running:
            return
        self._running = True
        h = getattr(self.driver, "health", None)
        if h is not None:
            h.add_listener(self._watchdog.wake)
        self.tracker.add_listener(self._on_pose)
        self._watchdog.start()

    def stop(self) -> None:
        """Detach and hold the arm (the driver's close() then stops the script and reads it back)."""
        if not self._running:
            return
        self._running = False
        self.tracker.remove_listener(self._on_pose)
        h = getattr(self.driver, "health", None)
        if h is not None:
            h.remove_listener(self._watchdog.wake)
        self._watchdog.stop()
        with self._lock:
            self.path.disengage("stopped")
        try:
            self.driver.hold("teleop stopped")
        except Exception as exc:  # noqa: BLE001 - the driver's close() still stops the script
            log.warning("arm path: hold at stop failed: %s", exc)

    def _note(self, what: str) -> None:
        self.events.append((now(), what))
        del self.events[:-200]

    # -- the clutch ------------------------------------------------------------------------------
    def engage(self) -> None:
        """Re-engage (the dashboard's key, or a test): resume the driver and engage on the next pose."""
        with self._lock:
            self.driver.resume()
            self._want_engage = True
            self._note("engage requested")

    def disengage(self, reason: str = "disengaged") -> None:
        with self._lock:
            self._want_engage = False
            self.path.disengage(reason)
            self._note(reason)

    # -- the events -------------------------------------------------------------------------------
    def _on_pose(self, sample) -> None:
        from glovity.paths.arm import ArmFeedback

        if not self._running:
            return
        t_in = float(sample.t_s)
        self.meter.note_input(t_in)
        try:
            t = now()
            fb = ArmFeedback.from_status(self.driver.status())
            with self._lock:
                if sample.valid:
                    self._last_pose_t = t_in
                clutch = getattr(sample, "clutch", None)
                if clutch is not None:
                    if clutch and not self._clutch:
                        self.driver.resume()
                        self._want_engage = True
                        self._note("clutch in")
                    elif not clutch and self._clutch:
                        self._want_engage = False
                        self.path.disengage("clutch released")
                        self._note("clutch out")
                    self._clutch = bool(clutch)
                if self._want_engage and not self._reasons(t):
                    ok, why = self.path.engage(t, fb, sample)
                    if ok:
                        self._want_engage = False
                        self.safety.leave(t)
                        self._note("engaged")
                cmd = self.path.step(t, sample, fb)
                self.last_command = cmd
            if cmd.moving and not self.safety.safe:
                self.driver.set_target_q(cmd.q_rad, t)
                self.meter.note_output(t_in, now())
            else:
                self.meter.note_skipped()
        except Exception as exc:  # keep the reader alive; the arm holds (its targets time out)
            self.step_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            self.meter.note_error()
            log.warning("arm path: step failed: %s", self.last_error)

    def note_force(self, wrench_ft, t_s: float) -> str | None:
        """A compensated FT300 wrench: the path's force limit and the driver's force guard."""
        with self._lock:
            was = self.path.state
            why = self.path.note_force(wrench_ft, t_s)
            if why is not None and was != "force_stop":
                self.force_stops += 1
                self._want_engage = False
                self._note(f"force stop: {why}")
        self.driver.note_force(wrench_ft, t_s)
        return why

    # -- safety -------------------------------------------------------------------------------------
    def _reasons(self, t: float) -> list[tuple[str, str]]:
        out = []
        if self.tracker.is_stale(t) or is_stale(self._last_pose_t, t, self.path.cfg.tracker_stale_s):
            age = "ever" if self._last_pose_t is None else f"{1000 * (t - self._last_pose_t):.0f} ms"
            out.append(("tracker", f"tracker stale (no valid pose for {age})"))
        h = getattr(self.driver, "health", None)
        if h is not None:
            snap = h.snapshot()
            if snap.state is not LinkState.OK:
                out.append(("ur5e", snap.message or f"UR5e {snap.state.value}"))
        return out

    def check(self, t: float) -> bool:
        if not self._running:
            return self.safety.safe
        with self._lock:
            reasons = self._reasons(t)
            tracker_bad = any(d == "tracker" for d, _ in reasons)
            if tracker_bad:
                self.tracker_health.stale(next(m for d, m in reasons if d == "tracker"))
            elif self._last_pose_t is not None:
                self.tracker_health.ok()
            # engaged, or held by the path itself because the arm stopped (paused) or the tracker went stale
            engaged = self.path.state in ("engaged", "stale", "paused")
            if not reasons or (not engaged and not self.safety.safe and not self._want_engage):
                # nothing to protect while the clutch is open: the arm holds anyway
                return self.safety.safe
            t_fault = t
            if tracker_bad and self._last_pose_t is not None:
                t_fault = min(t_fault, self._last_pose_t)
            h = getattr(self.driver, "health", None)
            if h is not None and h.state is not LinkState.OK:
                t_fault = min(t_fault, h.snapshot().since_s)
            ev = self.safety.enter(reasons, t_fault, t)
            if ev is None:
                return True
            self._want_engage = False
            self.path.disengage(f"{ev['reason']}: re-engage to resume")
            self._note(f"safe: {ev['reason']}")
        try:
            self.driver.hold(ev["reason"])
        except Exception as exc:  # noqa: BLE001 - reported: a hold that did not go out is not safe
            self.safety.action_failed(f"UR5e at {getattr(self.driver.config, 'host', '?')}: hold failed: {exc}", ev)
            return True
        self.safety.acted(now(), "hold", ev)
        log.warning("arm path: safe state (the arm holds): %s", ev["reason"])
        return True

    def status(self) -> dict:
        cmd = self.last_command
        st = self.driver.status()
        return {
            **self.meter.snapshot(),
            **self.safety.snapshot(),
            "state": self.path.state,
            "path_reason": self.path.reason,
            "clutch": self._clutch,
            "engage_pending": self._want_engage,
            "force_stops": self.force_stops,
            "step_errors": self.step_errors,
            "last_error": self.last_error or None,
            "q_target_rad": None if cmd is None else _vec(cmd.q_rad),
            "tcp_target": None if cmd is None else _vec(cmd.tcp_pose),
            "q_rad": _vec(st.q_rad),
            "tcp_pose": _vec(st.tcp_pose),
            "driver_state": st.state,
            "safety_status_bits": st.safety_status_bits,
            "force_stop": st.force_stop,
        }


def _vec(v):
    if v is None:
        return None
    a = np.asarray(v, dtype=float)
    return [round(float(x), 5) if np.isfinite(x) else None for x in a.reshape(-1)]
