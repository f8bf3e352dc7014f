"""The wrench-feedback path at run time: FT300 sample -> (pure) pipeline -> one forearm sync write.

Event-driven by `FT300.add_listener`: each valid frame is processed on the FT reader thread the
moment it is parsed (no queue, no polling): the pure `paths.wrench_path.WrenchPipeline` (tare,
filter, Eq. 1-2), then one sync write of the four goal positions. The forearm's slower status read
runs on the forearm's own thread, right after a write (devices/forearm/bus.py): it never runs on
the FT reader thread, so a silent or babbling servo bus cannot make the FT stream look stale (CI:
with the read on this thread, a babbling bus kept it 147 ms from the next frame). A command waits
at most `bus_wait_s` for the bus, else it is skipped (`bus_busy`). Corrupt frames never reach this
path: the FT driver drops them. Latency: the frame's arrival (`WrenchSample.t_s`) -> the sync-write bytes handed
to the OS (`Forearm.last_write_t`).

Safe state (row `wrench` of `runtime.safety.POLICIES`): the servos at neutral (one sync write, no
host slew; the Goal Position registers are read back when `verify_neutral`). The path enters it
when `paths.wrench_path.safe_reasons` says so:
  - no valid FT frame for `stale_after_s` (checked every `watchdog_period_s` on the path's own
    thread), or
  - the FT300's health is not OK (STALE, LOST, FAULT: the driver's listener wakes the path's thread
    at once), or
  - the forearm's health is not OK (a status read failed, the port is lost: then nothing can be
    commanded, and the servos rely on their Bus Watchdog, which stops them `bus_watchdog_ms` after
    the last packet).
It stays there while any reason holds; the forearm keeps its watchdog fed. The first valid frame
with both devices OK leaves it: the filter restarts and the forearm ramps (ramp_s) from where the
servos are to the mapped angles. Every episode is kept in `safe_events` (the `PathSafety` events,
plus `neutral` and `t_neutral_s`, the names of the first version).

A forearm hardware error (ForearmHardwareError: torque already off) stops the path for good: `fault`
holds the error and later samples are ignored. A failed neutral (not confirmed by the read-back) is
an error naming the servo, logged and counted (`neutral_failures`), never swallowed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from glovity.devices.health import LinkState
from glovity.errors import DeviceError
from glovity.paths.wrench_path import WrenchPathConfig, WrenchPipeline, safe_reasons
from glovity.runtime.clock import PathMeter
from glovity.runtime.safety import POLICIES, PathSafety, Watchdog

log = logging.getLogger(__name__)


def _health_of(dev):
    h = getattr(dev, "health", None)
    return h if h is not None and hasattr(h, "snapshot") else None


def _state(dev) -> tuple[LinkState | None, str]:
    h = _health_of(dev)
    if h is None:
        return None, ""
    s = h.snapshot()
    return s.state, s.message


class WrenchPath:
    """Wires one FT300 to one Forearm. Devices are injected (connected by the caller); start()/stop()."""

    MAX_EVENTS = PathSafety.MAX_EVENTS
    name = "wrench"

    def __init__(
        self,
        ft,
        forearm,
        mapper,
        wrench_filter=None,
        tare=None,
        gravity_fn: Callable[[], np.ndarray] | None = None,
        config: WrenchPathConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or WrenchPathConfig()
        self.config.validate()
        self.ft = ft
        self.forearm = forearm
        self.pipeline = WrenchPipeline(mapper, wrench_filter, tare)
        g = np.asarray(self.config.gravity_in_sensor_mps2, dtype=float)
        self._gravity_fn = gravity_fn or (lambda: g)
        self._clock = clock
        self._lock = threading.Lock()
        self._running = False
        self._last_sample_t: float | None = None
        self.policy = POLICIES["wrench"]
        self.safety = PathSafety(self.policy)
        self.meter = PathMeter("wrench", latency_window=self.config.latency_window)
        self._watchdog = Watchdog("wrench", self.config.watchdog_period_s, self._watch)
        self._neutral_done = False  # the neutral of this episode was written (and confirmed)
        self._next_neutral_try = 0.0
        self.stale_events = 0  # episodes caused by the FT stream
        self.samples = 0
        self.late_cycles = 0
        self.errors = 0
        self.saturated = 0
        self.missed_frames = 0
        self.superseded = 0  # valid frames not commanded: a newer one came in the same read
        self.bus_busy = 0  # frames not commanded: the forearm's bus stayed busy for bus_wait_s
        self.neutral_failures = 0
        self.last_neutral_error: str = ""
        self._last_neutral_exc: DeviceError | None = None
        self._last_seq: int | None = None
        self.fault: BaseException | None = None
        self.last_raw: np.ndarray | None = None
        self.last_compensated: np.ndarray | None = None
        self.last_wrench: np.ndarray | None = None  # compensated and filtered: what the mapping saw
        self.last_target_deg: np.ndarray | None = None
        self.last_command_deg: np.ndarray | None = None
        self.last_neutral_t: float | None = None  # when the last safe-state neutral command was written
        self.on_cycle: Callable[[dict], None] | None = None  # optional observer (CLI, bench, recorder)

    # the pure parts, by their first names
    mapper = property(lambda self: self.pipeline.mapper)
    filter = property(lambda self: self.pipeline.filter)
    tare = property(lambda self: self.pipeline.tare)

    @property
    def safe(self) -> bool:
        return self.safety.safe

    @property
    def safe_reason(self) -> str:
        return self.safety.reason

    @property
    def safe_events(self) -> deque:
        return self.safety.events

    @property
    def resumes(self) -> int:
        return self.safety.resumes

    @property
    def stale(self) -> bool:
        """In the safe state (kept for callers of the first version: it meant "FT stream stale")."""
        return self.safe

    # -- lifecycle ------------------------------------------------------------
    def __enter__(self) -> WrenchPath:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        if self._running:
            return
        self._running = True
        for dev in (self.ft, self.forearm):
            h = _health_of(dev)
            if h is not None:
                h.add_listener(self._watchdog.wake)
        self.ft.add_listener(self._on_sample)
        self._watchdog.start()

    def stop(self) -> None:
        """Detach from both devices and command neutral (the caller closes the devices)."""
        if not self._running:
            return
        self._running = False
        remove = getattr(self.ft, "remove_listener", None)
        if remove is not None:
            remove(self._on_sample)
        for dev in (self.ft, self.forearm):
            h = _health_of(dev)
            if h is not None:
                h.remove_listener(self._watchdog.wake)
        self._watchdog.stop(timeout_s=1.0)
        with self._lock:
            if self.fault is None and getattr(self.forearm, "torque_on", False) and self._forearm_ok():
                self._command_neutral("stop")

    # -- the cycle --------------------------------------------------------------
    def _forearm_ok(self) -> bool:
        h = _health_of(self.forearm)
        return h is None or h.state is LinkState.OK

    def _reasons(self, now: float) -> list[tuple[str, str]]:
        fs, fm = _state(self.ft)
        ast, am = _state(self.forearm)
        return safe_reasons(now, self._last_sample_t, self.config.stale_after_s, fs, fm, ast, am)

    def process(self, wrench_raw, t_arrival_s: float, superseded: bool = False) -> np.ndarray | None:
        """One cycle for a valid sample; returns the commanded angles (None if the path is faulted or safe).

        A superseded sample (a newer one came in the same read, after this thread was busy) counts as fresh
        input and goes through the safety checks, but is not commanded: commanding it would delay the newer
        one by a whole cycle and its status read, which is how one slow forearm reply used to snowball into
        a backlog, a stale stream and the servos at neutral (make demo: 69 safe episodes in 30 s)."""
        self.meter.note_input(t_arrival_s)
        with self._lock:
            if self.fault is not None or not self._running:
                return None
            self._last_sample_t = t_arrival_s
            if not self._forearm_ok():
                self._enter_safe([("forearm", "forearm not OK")], t_arrival_s)
                self.meter.note_skipped()
                return None
            if self.safe:
                if self._reasons(t_arrival_s):
                    self.meter.note_skipped()
                    return None
                self._leave_safe(t_arrival_s)
            if superseded:
                self.superseded += 1
                self.meter.note_skipped()
                return None
            raw = np.asarray(wrench_raw, dtype=float).reshape(6)
            comp, w, target = self.pipeline.step(raw, t_arrival_s, self._gravity_fn())
            try:
                cmd = self.forearm.set_angles_deg(target, wait_s=self.config.bus_wait_s)
                if cmd is None:  # the bus stayed busy (a status read waiting on a silent line): the next frame
                    self.bus_busy += 1
                    self.meter.note_skipped()
                    return None
                written = self.forearm.last_write_t
                lat = written - t_arrival_s
                self.meter.note_output(t_arrival_s, written)
                self.samples += 1
                if lat > self.config.frame_period_s:
                    self.late_cycles += 1
                self.last_raw, self.last_compensated, self.last_wrench = raw, comp, w
                self.last_target_deg, self.last_command_deg = target, cmd
            except DeviceError as exc:
                self._device_error(exc, t_arrival_s)
                return None
        if self.on_cycle is not None:
            self.on_cycle({"t_s": t_arrival_s, "latency_s": lat})
        return cmd

    def _device_error(self, exc: DeviceError, now: float) -> None:
        from glovity.devices.forearm.bus import ForearmHardwareError

        if isinstance(exc, ForearmHardwareError):
            self._set_fault(exc)
            return
        # the forearm's health has moved (LOST / STALE): safe until it is back
        self._enter_safe([("forearm", str(exc))], now)
        self._watchdog.wake()

    def _on_sample(self, sample) -> None:
        seq = getattr(sample, "seq", None)
        if seq is not None:
            if self._last_seq is not None and seq > self._last_seq + 1:
                self.missed_frames += seq - self._last_seq - 1  # valid frames this path never saw
            self._last_seq = seq
        if getattr(sample, "saturated", False):
            self.saturated += 1  # still used: the mapping clamps, and full scale is the truth we have
        try:
            self.process(sample.wrench, sample.t_s, superseded=getattr(sample, "superseded", False))
        except Exception as exc:  # never let the FT reader thread die with the servos pressing
            self.errors += 1
            self.meter.note_error()
            log.exception("wrench path: cycle failed")
            with self._lock:
                self._set_fault(exc)

    def _set_fault(self, exc: BaseException) -> None:
        """Stop for good (caller holds the lock). A hardware error has already turned torque off; anything
        else gets a neutral command, and a failure of that is reported, not swallowed."""
        from glovity.devices.forearm.bus import ForearmHardwareError

        if self.fault is None:
            self.fault = exc
            log.error("wrench path stopped: %s", exc)
        if not isinstance(exc, ForearmHardwareError) and getattr(self.forearm, "torque_on", False):
            self._command_neutral("fault")

    # -- safe state -----------------------------------------------------------------
    def _enter_safe(self, reasons: list[tuple[str, str]], now: float) -> None:
        if self.safe:
            self.safety.enter(reasons, now, now)  # a device that becomes a reason meanwhile joins the record
            return
        devices = sorted({d for d, _ in reasons})
        # When the fault began: for the FT stream, right after its last valid frame (a conservative
        # bound); for the forearm, when its health left OK.
        t_fault = now
        if "ft300" in devices and self._last_sample_t is not None:
            t_fault = min(t_fault, self._last_sample_t)
        ah = _health_of(self.forearm)
        if "forearm" in devices and ah is not None:
            snap = ah.snapshot()
            if snap.state is not LinkState.OK:
                t_fault = min(t_fault, snap.since_s)
        ev = self.safety.enter(reasons, t_fault, now)
        if ev is None:
            return
        ev["neutral"] = "pending"
        ev["t_neutral_s"] = None
        self._neutral_done = False
        self._next_neutral_try = 0.0
        if "ft300" in devices:
            self.stale_events += 1
        healths = {d: _health_of(self.ft if d == "ft300" else self.forearm) for d in devices}
        lost = [d for d, h in healths.items() if h is not None and h.state is LinkState.LOST]
        if lost:  # the driver has said why, once
            log.warning("wrench path: safe state (servos to neutral): %s lost", " and ".join(lost))
        else:
            log.warning("wrench path: safe state (servos to neutral): %s", self.safe_reason)

    def _leave_safe(self, now: float) -> None:
        self.safety.leave(now)
        self.pipeline.reset()
        self.forearm.restart_ramp()
        log.info("wrench path: both devices OK again; ramping back from neutral")

    def _command_neutral(self, why: str) -> bool:
        """Neutral, confirmed by reading the goals back when the forearm is OK; False (reported) if not."""
        verify = self.config.verify_neutral and self._forearm_ok()
        try:
            self.forearm.go_neutral(verify=verify) if verify else self.forearm.go_neutral()
        except DeviceError as exc:
            self.neutral_failures += 1
            self.last_neutral_error = str(exc)
            self._last_neutral_exc = exc
            log.error("wrench path: neutral (%s) failed: %s", why, exc)
            return False
        self.last_neutral_t = self.forearm.last_write_t
        return True

    def _set_action(self, ev: dict, how: str, t: float | None = None) -> None:
        ev["neutral"] = how
        if t is not None:
            ev["t_neutral_s"] = t
            self.safety.acted(t, how, ev)
        elif how.startswith("failed"):
            self.safety.action_failed(how[len("failed: ") :], ev)
        else:
            self.safety.mark(how, ev)

    def check_stale(self, now_s: float | None = None) -> bool:
        """Enter the safe state when a reason holds and command neutral once per episode (the watchdog
        thread calls this); returns whether the path is safe."""
        now = self._clock() if now_s is None else now_s
        with self._lock:
            if self.fault is not None or not self._running:
                return self.safe
            hw = getattr(self.forearm, "hardware_fault", None)
            if hw is not None:  # seen by the forearm's own status reads (keepalive): torque is off
                self._set_fault(hw)
                return self.safe
            reasons = self._reasons(now)
            if not reasons:
                return self.safe  # leaving the safe state waits for a valid frame (process())
            self._enter_safe(reasons, now)
            ev = self.safety.current
            if self._neutral_done or now < self._next_neutral_try:
                return True
            if not getattr(self.forearm, "connected", True) or not getattr(self.forearm, "torque_on", False):
                if ev is not None and ev["neutral"] == "pending":
                    # lost forearm: nothing can be written; its Bus Watchdog stops the servos
                    self._set_action(ev, "unreachable")
                self._next_neutral_try = now + 0.05
                return True
            if self._command_neutral(self.safe_reason):
                self._neutral_done = True
                if ev is not None and self.last_neutral_t is not None:
                    how = "confirmed" if self.config.verify_neutral and self._forearm_ok() else "sent"
                    self._set_action(ev, how, self.last_neutral_t)
            else:
                self._next_neutral_try = now + 0.2  # retry, without flooding the log
                if ev is not None:
                    from glovity.devices.forearm.bus import ForearmLinkError

                    ah = _health_of(self.forearm)
                    no_reply = isinstance(self._last_neutral_exc, ForearmLinkError)
                    if no_reply or (ah is not None and ah.state is LinkState.LOST):
                        # the bus went away, or the servos do not answer (a stalled or babbling line): nothing
                        # confirms the neutral; their Bus Watchdog stops them (the hardware backstop), the path
                        # stays safe and tries again. A servo that answers with a wrong goal is a failure.
                        self._set_action(ev, "unreachable")
                    else:
                        self._set_action(ev, f"failed: {self.last_neutral_error}")
            return True

    def _watch(self, now: float) -> None:
        if self._running:
            self.check_stale()

    # -- stats ----------------------------------------------------------------------
    @property
    def last_sample_t(self) -> float | None:
        return self._last_sample_t

    def latencies_s(self) -> np.ndarray:
        return self.meter.latencies_s()

    def fault_to_safe_ms(self) -> list[float]:
        return self.safety.fault_to_safe_ms()

    def stats(self) -> dict:
        now = self._clock()
        m = self.meter.snapshot(now)
        saf = self.safety.snapshot()

        def vec(v):
            return None if v is None else [round(float(x), 4) for x in v]

        def health(dev):
            h = _health_of(dev)
            if h is None:
                return None
            s = h.snapshot()
            return {"state": s.state.value, "message": s.message, "losses": s.losses, "recoveries": s.recoveries}

        return {
            "samples": self.samples,
            "rate_hz": m["rate_hz"],
            "input_hz": m["input_hz"],
            "latency_p50_ms": m["latency_p50_ms"],
            "latency_p99_ms": m["latency_p99_ms"],
            "latency_max_ms": m["latency_max_ms"],
            "late_cycles": self.late_cycles,
            "stale": self.safe,
            "safe": self.safe,
            "safe_reason": self.safe_reason,
            "stale_events": self.stale_events,
            "safe_events": saf["episodes"],
            "fault_to_safe_ms_max": saf["fault_to_safe_ms_max"],
            "neutral_failures": self.neutral_failures,
            "resumes": self.resumes,
            "errors": self.errors,
            "saturated": self.saturated,
            "missed_frames": self.missed_frames,
            "superseded": self.superseded,
            "bus_busy": self.bus_busy,
            "fault": None if self.fault is None else str(self.fault),
            "ft_health": health(self.ft),
            "forearm_health": health(self.forearm),
            "wrench_raw": vec(self.last_raw),
            "wrench_compensated": vec(self.last_compensated),
            "wrench": vec(self.last_wrench),
            "target_deg": vec(self.last_target_deg),
            "command_deg": vec(self.last_command_deg),
        }

    def status(self) -> dict:
        """The runtime's view of this path: the meter, the safety episodes, the last values."""
        st = self.stats()
        return {
            **self.meter.snapshot(),
            **self.safety.snapshot(),
            "fault": st["fault"],
            "neutral_failures": self.neutral_failures,
            "missed_frames": self.missed_frames,
            "superseded": self.superseded,
            "bus_busy": self.bus_busy,
            "saturated": self.saturated,
            "late_cycles": self.late_cycles,
        }
