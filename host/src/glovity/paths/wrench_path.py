"""Runtime wrench-feedback path: FT sample -> tare -> dynamic-window filter -> Eq. 1-2 -> forearm.

Driven by `FT300.add_listener`, so each valid frame is processed on the FT
reader thread the moment it is parsed (no queue, no polling): compensate
(optional tare), filter, map, one sync write of the four goal positions, then
(when due) the forearm's slower status read, which therefore never delays a
command. Corrupt frames never reach this path: the FT driver drops them.

Safe state: the servos at neutral (one sync write, no host slew; the Goal
Position registers are read back when `verify_neutral`). The path enters it
when
  - no valid FT frame arrived for `stale_after_s` (checked every
    `watchdog_period_s` on the path's own thread), or
  - the FT300's health is not OK (STALE, LOST, FAULT: the driver's listener
    wakes the path's thread at once), or
  - the forearm's health is not OK (a status read failed, the port is lost:
    then nothing can be commanded, and the servos rely on their Bus Watchdog,
    which stops them `bus_watchdog_ms` after the last packet).
It stays there while any reason holds; the forearm keeps its watchdog fed. The
first valid frame with both devices OK leaves it: the filter restarts and the
forearm ramps (ramp_s) from where the servos are to the mapped angles. Every
episode is kept in `safe_events` with the time from its detection to the
neutral command (`fault_to_safe_ms`).

A forearm hardware error (ForearmHardwareError: torque already off) stops the
path for good: `fault` holds the error and later samples are ignored. A
failed neutral (not confirmed by the read-back) is an error naming the servo,
logged and counted (`neutral_failures`), never swallowed.

Stats: rate, latency from frame arrival (WrenchSample.t_s, the monotonic time
the FT driver parsed its last byte) to the sync-write bytes handed to the OS
(Forearm.last_write_t), p50/p99/max over the last `latency_window` samples,
safe episodes, resumes, late cycles (latency above one frame period), and both
devices' health.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)

STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass
class WrenchPathConfig:
    stale_after_s: float = bounded(0.05, 0.015, 0.5, "s")  # no valid FT frame for this long => neutral
    watchdog_period_s: float = bounded(0.01, 0.001, 0.05, "s")
    frame_period_s: float = bounded(0.01, 0.001, 0.1, "s")  # FT300 stream period; a slower cycle is "late"
    gravity_in_sensor_mps2: tuple[float, float, float] = bounded((0.0, 0.0, -STANDARD_GRAVITY_MPS2), -20.0, 20.0)
    latency_window: int = bounded(6000, 10, 1_000_000)  # 60 s at 100 Hz
    verify_neutral: bool = True  # read the goal registers back after the neutral command

    def validate(self) -> None:
        check_fields(self)
        if self.watchdog_period_s > self.stale_after_s:
            raise ConfigError(
                f"watchdog_period_s ({self.watchdog_period_s}) must not exceed stale_after_s ({self.stale_after_s})"
            )


def _health_of(dev):
    h = getattr(dev, "health", None)
    return h if h is not None and hasattr(h, "snapshot") else None


class WrenchPath:
    """Wires one FT300 to one Forearm. Devices are injected (connected by the caller); start()/stop()."""

    MAX_EVENTS = 200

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
        self.mapper = mapper
        self.filter = wrench_filter
        self.tare = tare
        g = np.asarray(self.config.gravity_in_sensor_mps2, dtype=float)
        self._gravity_fn = gravity_fn or (lambda: g)
        self._clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._running = False
        self._last_sample_t: float | None = None
        self._arrivals: deque[float] = deque(maxlen=512)
        self._lat: deque[float] = deque(maxlen=self.config.latency_window)
        self.safe = False  # in the safe state (servos sent to neutral), for `safe_reason`
        self.safe_reason = ""
        self._neutral_done = False  # the neutral of this episode was written (and confirmed)
        self._next_neutral_try = 0.0
        self._event: dict | None = None
        self.safe_events: deque[dict] = deque(maxlen=self.MAX_EVENTS)
        self.stale_events = 0  # episodes caused by the FT stream
        self.resumes = 0
        self.samples = 0
        self.late_cycles = 0
        self.errors = 0
        self.saturated = 0
        self.missed_frames = 0
        self.neutral_failures = 0
        self.last_neutral_error: str = ""
        self._last_seq: int | None = None
        self.fault: BaseException | None = None
        self.last_raw: np.ndarray | None = None
        self.last_wrench: np.ndarray | None = None
        self.last_target_deg: np.ndarray | None = None
        self.last_command_deg: np.ndarray | None = None
        self.last_neutral_t: float | None = None  # when the last safe-state neutral command was written
        self.on_cycle: Callable[[dict], None] | None = None  # optional observer (CLI, bench)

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
        self._stop.clear()
        self._running = True
        for dev in (self.ft, self.forearm):
            h = _health_of(dev)
            if h is not None:
                h.add_listener(self._on_health)
        self.ft.add_listener(self._on_sample)
        self._watchdog = threading.Thread(target=self._watchdog_loop, name="wrench-watchdog", daemon=True)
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
                h.remove_listener(self._on_health)
        self._stop.set()
        self._wake.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
            self._watchdog = None
        with self._lock:
            if self.fault is None and getattr(self.forearm, "torque_on", False) and self._forearm_ok():
                self._command_neutral("stop")

    # -- the cycle --------------------------------------------------------------
    def _forearm_ok(self) -> bool:
        h = _health_of(self.forearm)
        if h is None:
            return True
        from glovity.devices.health import LinkState

        return h.state is LinkState.OK

    def _reasons(self, now: float) -> list[tuple[str, str]]:
        """Why the path must be safe now: (device, message) pairs; empty when it may drive the servos."""
        from glovity.devices.health import LinkState

        out = []
        fh = _health_of(self.ft)
        if fh is not None:
            snap = fh.snapshot()
            if snap.state not in (LinkState.OK, LinkState.CONNECTING):
                out.append(("ft300", snap.message or f"FT300 {snap.state.value}"))
        if self._last_sample_t is not None and now - self._last_sample_t > self.config.stale_after_s:
            if not out:
                out.append(
                    ("ft300", f"no valid FT frame for {1000 * (now - self._last_sample_t):.0f} ms (stream stale)")
                )
        ah = _health_of(self.forearm)
        if ah is not None:
            snap = ah.snapshot()
            if snap.state is not LinkState.OK:
                out.append(("forearm", snap.message or f"forearm {snap.state.value}"))
        return out

    def process(self, wrench_raw, t_arrival_s: float) -> np.ndarray | None:
        """One cycle for a valid sample; returns the commanded angles (None if the path is faulted or safe)."""
        with self._lock:
            if self.fault is not None or not self._running:
                return None
            self._last_sample_t = t_arrival_s
            self._arrivals.append(t_arrival_s)
            if not self._forearm_ok():
                self._enter_safe([("forearm", "forearm not OK")], t_arrival_s)
                return None
            if self.safe:
                if self._reasons(t_arrival_s):
                    return None
                self._leave_safe()
            raw = np.asarray(wrench_raw, dtype=float).reshape(6)
            w = raw
            if self.tare is not None:
                from glovity.paths.tare import compensate

                w = compensate(raw, self._gravity_fn(), self.tare)
            if self.filter is not None:
                w = self.filter.update(w, t_arrival_s)
            target = self.mapper.map(w)
            try:
                cmd = self.forearm.set_angles_deg(target)
                written = self.forearm.last_write_t
                lat = written - t_arrival_s
                self._lat.append(lat)
                self.samples += 1
                if lat > self.config.frame_period_s:
                    self.late_cycles += 1
                self.last_raw, self.last_wrench, self.last_target_deg, self.last_command_deg = raw, w, target, cmd
                self.forearm.service()  # status read, after the write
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
        self._wake.set()

    def _on_sample(self, sample) -> None:
        seq = getattr(sample, "seq", None)
        if seq is not None:
            if self._last_seq is not None and seq > self._last_seq + 1:
                self.missed_frames += seq - self._last_seq - 1  # valid frames this path never saw
            self._last_seq = seq
        if getattr(sample, "saturated", False):
            self.saturated += 1  # still used: the mapping clamps, and full scale is the truth we have
        try:
            self.process(sample.wrench, sample.t_s)
        except Exception as exc:  # never let the FT reader thread die with the servos pressing
            self.errors += 1
            log.exception("wrench path: cycle failed")
            with self._lock:
                self._set_fault(exc)

    def _on_health(self, snap) -> None:
        # Runs on the thread that changed the health, possibly holding a driver lock: only wake ours.
        self._wake.set()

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
            return
        self.safe = True
        self.safe_reason = "; ".join(m for _, m in reasons)
        self._neutral_done = False
        self._next_neutral_try = 0.0
        devices = sorted({d for d, _ in reasons})
        if "ft300" in devices:
            self.stale_events += 1
        # When the fault began: for the FT stream, right after its last valid frame (a conservative
        # bound); for the forearm, when its health left OK.
        t_fault = now
        if "ft300" in devices and self._last_sample_t is not None:
            t_fault = min(t_fault, self._last_sample_t)
        ah = _health_of(self.forearm)
        if "forearm" in devices and ah is not None:
            snap = ah.snapshot()
            if snap.state.value != "ok":
                t_fault = min(t_fault, snap.since_s)
        self._event = {
            "devices": devices,
            "reason": self.safe_reason,
            "t_fault_s": t_fault,
            "t_safe_s": now,
            "t_neutral_s": None,
            "fault_to_safe_ms": None,
            "neutral": "pending",
        }
        self.safe_events.append(self._event)
        from glovity.devices.health import LinkState

        healths = {d: _health_of(self.ft if d == "ft300" else self.forearm) for d in devices}
        lost = [d for d, h in healths.items() if h is not None and h.state is LinkState.LOST]
        if lost:  # the driver has said why, once
            log.warning("wrench path: safe state (servos to neutral): %s lost", " and ".join(lost))
        else:
            log.warning("wrench path: safe state (servos to neutral): %s", self.safe_reason)

    def _leave_safe(self) -> None:
        self.safe = False
        self.safe_reason = ""
        self.resumes += 1
        if self.filter is not None:
            self.filter.reset()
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
            log.error("wrench path: neutral (%s) failed: %s", why, exc)
            return False
        self.last_neutral_t = self.forearm.last_write_t
        return True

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
            if self._neutral_done or now < self._next_neutral_try:
                return True
            if not getattr(self.forearm, "connected", True) or not getattr(self.forearm, "torque_on", False):
                ev = self._event
                if ev is not None and ev["neutral"] == "pending":
                    ev["neutral"] = "unreachable"  # lost forearm: its Bus Watchdog stops the servos
                self._next_neutral_try = now + 0.05
                return True
            if self._command_neutral(self.safe_reason):
                self._neutral_done = True
                ev = self._event
                if ev is not None:
                    ev["t_neutral_s"] = self.last_neutral_t
                    ev["neutral"] = "confirmed" if self.config.verify_neutral and self._forearm_ok() else "sent"
                    if self.last_neutral_t is not None:
                        ev["fault_to_safe_ms"] = round(1000.0 * (self.last_neutral_t - ev["t_fault_s"]), 3)
            else:
                self._next_neutral_try = now + 0.2  # retry, without flooding the log
                if self._event is not None:
                    self._event["neutral"] = f"failed: {self.last_neutral_error}"
            return True

    def _watchdog_loop(self) -> None:
        period = self.config.watchdog_period_s
        while not self._stop.is_set():
            self._wake.wait(period)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                self.check_stale()
            except Exception:  # keep watching whatever happens
                log.exception("wrench watchdog failed")

    # -- stats ----------------------------------------------------------------------
    @property
    def last_sample_t(self) -> float | None:
        return self._last_sample_t

    def latencies_s(self) -> np.ndarray:
        with self._lock:
            return np.array(self._lat, dtype=float)

    def fault_to_safe_ms(self) -> list[float]:
        with self._lock:
            return [e["fault_to_safe_ms"] for e in self.safe_events if e["fault_to_safe_ms"] is not None]

    def stats(self) -> dict:
        now = self._clock()
        with self._lock:
            lat = np.array(self._lat, dtype=float)
            arr = [t for t in self._arrivals if now - t <= 1.0]
            events = [dict(e) for e in self.safe_events]
        rate = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) >= 2 and arr[-1] > arr[0] else 0.0

        def ms(q):
            return float(np.percentile(lat, q) * 1000.0) if lat.size else None

        def vec(v):
            return None if v is None else [round(float(x), 4) for x in v]

        def health(dev):
            h = _health_of(dev)
            if h is None:
                return None
            s = h.snapshot()
            return {"state": s.state.value, "message": s.message, "losses": s.losses, "recoveries": s.recoveries}

        f2s = [e["fault_to_safe_ms"] for e in events if e["fault_to_safe_ms"] is not None]
        return {
            "samples": self.samples,
            "rate_hz": round(rate, 2),
            "latency_p50_ms": ms(50),
            "latency_p99_ms": ms(99),
            "latency_max_ms": float(lat.max() * 1000.0) if lat.size else None,
            "late_cycles": self.late_cycles,
            "stale": self.safe,
            "safe": self.safe,
            "safe_reason": self.safe_reason,
            "stale_events": self.stale_events,
            "safe_events": len(events),
            "fault_to_safe_ms_max": max(f2s) if f2s else None,
            "neutral_failures": self.neutral_failures,
            "resumes": self.resumes,
            "errors": self.errors,
            "saturated": self.saturated,
            "missed_frames": self.missed_frames,
            "fault": None if self.fault is None else str(self.fault),
            "ft_health": health(self.ft),
            "forearm_health": health(self.forearm),
            "wrench": vec(self.last_wrench),
            "target_deg": vec(self.last_target_deg),
            "command_deg": vec(self.last_command_deg),
        }


def load_run_config(path: str | None):
    """(WrenchMapConfig, forearm section dict, path section dict) from one file."""
    from glovity.config import from_mapping, load_file
    from glovity.errors import ConfigError
    from glovity.paths.wrench_map import WrenchMapConfig, load_map_config
    from glovity.paths.wrench_path import WrenchPathConfig

    if path is None:
        return load_map_config(), {}, WrenchPathConfig()
    data = dict(load_file(path))
    fa = data.pop("forearm", {})
    pa = data.pop("path", {})
    try:
        map_cfg = from_mapping(WrenchMapConfig, data)
        path_cfg = from_mapping(WrenchPathConfig, pa, "path")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if not isinstance(fa, dict):
        raise ConfigError(f"{path}: forearm: expected a table/object")
    return map_cfg, fa, path_cfg
