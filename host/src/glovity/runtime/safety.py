"""The safety policy of the rig, in one place: per path, what puts it in its safe state, what that
state is, how it is reached, and what brings the path back. Every runtime path (runtime/hand.py,
runtime/wrench.py, runtime/arm.py) takes its row of `POLICIES` and keeps its episodes in a
`PathSafety`; the runtime (runtime/runtime.py) stops every device in `STOP_ORDER` and reads each
one back (`readback.py`).

| path | input -> output | safe when | safe state (action) | resumes on |
|---|---|---|---|---|
| hand | glove -> RH56 | glove stale (no STATE for `glove_stale_s`) or not OK; RH56 not OK | the hand holds its last command (no new command; the bus repeats the last one written; an RH56 fault holds the last safe one) | a fresh glove frame with both OK, ramped from where the hand is (`bus.ramp_s`) |
| haptics | RH56 forces -> glove ERMs | no force reading for `hand_stale_s`; RH56 not OK; glove stale or not OK | every ERM off (HAPTICS all-off; the glove's 200 ms ERM watchdog is the backstop) | a fresh force reading with both OK |
| wrench | FT300 -> forearm servos | no valid FT frame for `stale_after_s`; FT300 or forearm not OK | servos at neutral (one sync write, Goal Position read back; the XL330 Bus Watchdog is the backstop) | a valid FT frame with both OK; the filter restarts, the forearm ramps from neutral (`forearm.ramp_s`) |
| arm | tracker -> UR5e | tracker stale (no valid pose for `tracker_stale_s`) or not OK; UR not OK (lost, protective or emergency stop) | the arm holds (the driver's command frozen: `URDriver.hold`; the arm path disengaged) | a fresh pose **and** a re-engage (the clutch pressed again, or `Runtime.engage_arm()`); after a UR stop also `URDriver.resume()` |

Start: every path ramps from the present state (the RH56 bus from the measured angles over
`bus.ramp_s`, the forearm from the present positions over `forearm.ramp_s`, the UR driver from the
arm's joints, the ERMs from off). A safe action that fails is an error naming the device: the
episode's `action` says `failed: ...`, it is counted, retried, and the run ends non-zero.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from glovity.runtime.clock import now


@dataclass(frozen=True)
class PathPolicy:
    path: str
    source: str  # the device the path's events come from
    sink: str  # the device it commands
    stale_key: str  # the rig config key of the input's staleness budget
    safe_when: str
    safe_state: str
    resume: str


POLICIES: dict[str, PathPolicy] = {
    "hand": PathPolicy(
        "hand",
        "glove",
        "rh56",
        "hand.path.glove_stale_s",
        "glove stale or not OK; RH56 not OK",
        "the hand holds its last command",
        "a fresh glove frame with both OK, ramped from where the hand is",
    ),
    "haptics": PathPolicy(
        "haptics",
        "rh56",
        "glove",
        "hand.path.hand_stale_s",
        "no RH56 force reading for hand_stale_s; RH56 not OK; glove stale or not OK",
        "every ERM off",
        "a fresh force reading with both OK",
    ),
    "wrench": PathPolicy(
        "wrench",
        "ft300",
        "forearm",
        "wrench.path.stale_after_s",
        "no valid FT frame for stale_after_s; FT300 or forearm not OK",
        "servos at neutral (goals read back)",
        "a valid FT frame with both OK, ramped from neutral",
    ),
    "arm": PathPolicy(
        "arm",
        "tracker",
        "ur5e",
        "arm.path.tracker_stale_s",
        "tracker stale or not OK; UR not OK (lost, protective or emergency stop)",
        "the arm holds (driver command frozen, path disengaged)",
        "a fresh pose and a re-engage (clutch pressed again, or Runtime.engage_arm())",
    ),
}

# The order the runtime stops the rig in: the outputs that touch the person first, then the robot.
STOP_ORDER = ("haptics", "hand", "wrench", "arm")


def health_reasons(devices: dict[str, object]) -> list[tuple[str, str]]:
    """(device, message) for every device whose health is not OK (devices without a health are OK)."""
    from glovity.devices.health import LinkState

    out = []
    for name, dev in devices.items():
        h = getattr(dev, "health", None)
        if h is None or not hasattr(h, "snapshot"):
            continue
        snap = h.snapshot()
        if snap.state is not LinkState.OK:
            out.append((name, snap.message or f"{name} {snap.state.value}"))
    return out


class PathSafety:
    """The safe-state episodes of one path (thread-safe). The path calls `enter` when a reason holds
    (a new episode returns its event), `acted`/`action_failed` when its safe action is done, and
    `leave` when it may run again. Events are plain dicts (JSON-ready):

        path, devices, reason, t_fault_s (the fault began: last valid input or the health change),
        t_safe_s (the path saw it), t_action_s (the safe action's bytes were written),
        fault_to_safe_ms (t_action_s - t_fault_s), action (pending, sent, confirmed, unreachable,
        failed: ...), t_resume_s
    """

    MAX_EVENTS = 200

    def __init__(self, policy: PathPolicy) -> None:
        self.policy = policy
        self._lock = threading.RLock()
        self.safe = False
        self.reason = ""
        self.events: deque[dict] = deque(maxlen=self.MAX_EVENTS)
        self.episodes = 0
        self.resumes = 0
        self.action_failures = 0
        self.last_action_error = ""
        self._event: dict | None = None

    @property
    def current(self) -> dict | None:
        return self._event if self.safe else None

    def enter(self, reasons: list[tuple[str, str]], t_fault_s: float, t_now_s: float | None = None) -> dict | None:
        """Begin an episode (returns its event) unless one is on (returns None; a device that becomes a reason
        during it is added to its `devices` and `reason`: the record names every device the path was safe for)."""
        with self._lock:
            if self.safe:
                ev = self._event
                if ev is not None:
                    new = [(d, m) for d, m in reasons if d not in ev["devices"]]
                    if new:
                        ev["devices"] = sorted(set(ev["devices"]) | {d for d, _ in new})
                        ev["reason"] = "; ".join([ev["reason"], *(m for _, m in new)])
                return None
            t = now() if t_now_s is None else t_now_s
            self.safe = True
            self.reason = "; ".join(m for _, m in reasons)
            self.episodes += 1
            self._event = {
                "path": self.policy.path,
                "devices": sorted({d for d, _ in reasons}),
                "reason": self.reason,
                "t_fault_s": min(t_fault_s, t),
                "t_safe_s": t,
                "t_action_s": None,
                "fault_to_safe_ms": None,
                "action": "pending",
                "t_resume_s": None,
            }
            self.events.append(self._event)
            return self._event

    def acted(self, t_action_s: float, how: str = "sent", event: dict | None = None) -> None:
        """The safe action of the current episode (or `event`) went out at t_action_s."""
        with self._lock:
            ev = event or self._event
            if ev is None:
                return
            ev["t_action_s"] = t_action_s
            ev["action"] = how
            ev["fault_to_safe_ms"] = round(1000.0 * (t_action_s - ev["t_fault_s"]), 3)

    def mark(self, how: str, event: dict | None = None) -> None:
        """Set the action's state without a time (e.g. 'unreachable': the output device is lost)."""
        with self._lock:
            ev = event or self._event
            if ev is not None and ev["action"] in ("pending", "unreachable"):
                ev["action"] = how

    def action_failed(self, error: str, event: dict | None = None) -> None:
        with self._lock:
            self.action_failures += 1
            self.last_action_error = error
            ev = event or self._event
            if ev is not None:
                ev["action"] = f"failed: {error}"

    def leave(self, t_now_s: float | None = None) -> bool:
        with self._lock:
            if not self.safe:
                return False
            self.safe = False
            self.reason = ""
            self.resumes += 1
            if self._event is not None:
                self._event["t_resume_s"] = now() if t_now_s is None else t_now_s
            return True

    def fault_to_safe_ms(self) -> list[float]:
        with self._lock:
            return [e["fault_to_safe_ms"] for e in self.events if e["fault_to_safe_ms"] is not None]

    def snapshot(self) -> dict:
        with self._lock:
            f2s = [e["fault_to_safe_ms"] for e in self.events if e["fault_to_safe_ms"] is not None]
            failed = [e for e in self.events if str(e["action"]).startswith("failed")]
            return {
                "safe": self.safe,
                "reason": self.reason,
                "episodes": self.episodes,
                "resumes": self.resumes,
                "fault_to_safe_ms_max": max(f2s) if f2s else None,
                "action_failures": self.action_failures,
                "last_action_error": self.last_action_error or None,
                "failed_episodes": len(failed),
                "events": [_public(e) for e in list(self.events)[-10:]],
            }


def _public(ev: dict) -> dict:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in ev.items()}


class Watchdog:
    """One path's safety thread: runs `check(now)` every `period_s`, and at once when `wake()` is called
    (a health listener: the device that changed state may hold a driver lock, so it only wakes us).
    An exception in `check` is logged and the watch goes on."""

    def __init__(self, name: str, period_s: float, check) -> None:
        self.name = name
        self.period_s = period_s
        self._check = check
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-watchdog", daemon=True)
        self._thread.start()

    def wake(self, *_args) -> None:
        self._wake.set()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            if self._thread is not threading.current_thread():
                self._thread.join(timeout=timeout_s)
            self._thread = None

    def _run(self) -> None:
        import logging

        log = logging.getLogger(__name__)
        while not self._stop.is_set():
            self._wake.wait(self.period_s)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                self._check(now())
            except Exception:  # keep watching whatever happens
                self.errors += 1
                log.exception("%s watchdog failed", self.name)
