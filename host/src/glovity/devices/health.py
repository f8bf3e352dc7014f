"""The fault model every driver reports through: one health record per device.

A driver's I/O thread catches its transport's errors (OSError, SerialException,
termios errors, timeouts, and any exception from a vendor SDK call) and moves
its `Health` through these states; the runtime and the CLI read `snapshot()`
or subscribe with `add_listener`, put that device's path into its safe state
while it is not OK, and report what happened at the end.

    CONNECTING -> OK <-> STALE        (no valid data for the stream's budget)
                  OK  -> LOST         (the port vanished or stopped answering)
                  LOST -> OK          (the same path came back: `recoveries` + 1)
                  any -> FAULT        (the device reports an error, or a safe action failed)
                  any -> CLOSED       (close() was called)

Every message names the port, the device and the fix.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


def exc_text(exc: BaseException) -> str:
    """A transport error as words: termios and some pyserial errors print as a tuple, '(5, 'Input/output
    error')'; this gives 'Input/output error (errno 5)'."""
    import errno as _errno

    code, text = getattr(exc, "errno", None), getattr(exc, "strerror", None)
    args = getattr(exc, "args", ())
    if code is None and len(args) == 2 and isinstance(args[0], int) and isinstance(args[1], str):
        code, text = args  # termios.error
    if isinstance(code, int) and text:
        name = _errno.errorcode.get(code, str(code))
        return f"{text} ({name})"
    msg = str(exc)
    return msg if msg else type(exc).__name__


class LinkState(enum.Enum):
    CONNECTING = "connecting"
    OK = "ok"
    STALE = "stale"
    LOST = "lost"
    FAULT = "fault"
    CLOSED = "closed"


@dataclass(frozen=True)
class HealthSnapshot:
    device: str
    port: str
    state: LinkState
    since_s: float  # time.monotonic() of the last state change
    message: str  # why it is in this state: names the port, the device and the fix ("" when OK)
    losses: int  # times it went LOST
    recoveries: int  # times it came back from LOST
    faults: int  # times it went to FAULT
    stale_events: int
    last_problem: str  # the most recent non-OK message, kept after recovery

    @property
    def ok(self) -> bool:
        return self.state is LinkState.OK

    @property
    def unrecovered(self) -> bool:
        """Lost or faulted and not back: commands exit non-zero when a device ends like this."""
        return self.state in (LinkState.LOST, LinkState.FAULT)

    def as_dict(self) -> dict:
        return {
            "device": self.device,
            "port": self.port,
            "state": self.state.value,
            "since_s": round(self.since_s, 6),
            "message": self.message,
            "losses": self.losses,
            "recoveries": self.recoveries,
            "faults": self.faults,
            "stale_events": self.stale_events,
            "last_problem": self.last_problem,
        }


@dataclass
class Health:
    """Thread-safe health of one device; drivers call the transition methods, readers take snapshots."""

    device: str
    port: str = ""
    clock: Callable[[], float] = time.monotonic
    _state: LinkState = LinkState.CONNECTING
    _since_s: float = 0.0
    _message: str = ""
    _losses: int = 0
    _recoveries: int = 0
    _faults: int = 0
    _stale_events: int = 0
    _last_problem: str = ""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _listeners: list = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._since_s = self.clock()

    # -- transitions (called by the driver) -----------------------------------
    def _set(self, state: LinkState, message: str) -> bool:
        with self._lock:
            if state is self._state and message == self._message:
                return False
            prev = self._state
            if state is LinkState.LOST and prev is not LinkState.LOST:
                self._losses += 1
            if state is LinkState.OK and prev is LinkState.LOST:
                self._recoveries += 1
            if state is LinkState.FAULT and prev is not LinkState.FAULT:
                self._faults += 1
            if state is LinkState.STALE and prev is not LinkState.STALE:
                self._stale_events += 1
            if state not in (LinkState.OK, LinkState.CONNECTING, LinkState.CLOSED) and message:
                self._last_problem = message
            changed = state is not prev
            self._state, self._message = state, message
            if changed:
                self._since_s = self.clock()
            listeners = list(self._listeners)
        snap = self.snapshot()
        for fn in listeners:
            try:
                fn(snap)
            except Exception:  # a listener must not break the driver's thread
                import logging

                logging.getLogger(__name__).exception("health listener %r failed", fn)
        return changed

    def ok(self) -> bool:
        return self._set(LinkState.OK, "")

    def stale(self, message: str) -> bool:
        return self._set(LinkState.STALE, message)

    def lost(self, message: str) -> bool:
        return self._set(LinkState.LOST, message)

    def fault(self, message: str) -> bool:
        return self._set(LinkState.FAULT, message)

    def closed(self) -> bool:
        return self._set(LinkState.CLOSED, "")

    def set_port(self, port: str) -> None:
        with self._lock:
            self.port = port

    # -- reading ----------------------------------------------------------------
    @property
    def state(self) -> LinkState:
        return self._state

    def snapshot(self) -> HealthSnapshot:
        with self._lock:
            return HealthSnapshot(
                self.device,
                self.port,
                self._state,
                self._since_s,
                self._message,
                self._losses,
                self._recoveries,
                self._faults,
                self._stale_events,
                self._last_problem,
            )

    def add_listener(self, fn: Callable[[HealthSnapshot], None]) -> None:
        """fn(snapshot) on every state change, on the thread that changed it (keep it short)."""
        with self._lock:
            self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[HealthSnapshot], None]) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)
