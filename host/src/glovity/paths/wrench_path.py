"""Runtime wrench-feedback path: FT sample -> tare -> dynamic-window filter -> Eq. 1-2 -> forearm.

Driven by `FT300.add_listener`, so each valid frame is processed on the FT
reader thread the moment it is parsed (no queue, no polling): compensate
(optional tare), filter, map, one sync write of the four goal positions, then
(when due) the forearm's slower status read, which therefore never delays a
command. Corrupt frames never reach this path: the FT driver drops them.

Watchdog: its own thread checks every `watchdog_period_s`; once a first sample
has arrived, if no valid frame arrives for `stale_after_s` the servos are
commanded to neutral at once (the retreat position; one sync write, no host
slew) and held there, and the watchdog keeps reading the servo status
(hardware errors) while no samples come. When samples resume, the filter restarts and the
forearm ramps back (ramp_s) from neutral to the mapped angles.

A forearm hardware error (ForearmHardwareError: torque already off) stops
the path: `fault` holds the error and later samples are ignored.

Stats: rate, latency from frame arrival (WrenchSample.t_s, the monotonic time
the FT driver parsed its last byte) to the sync-write bytes handed to the OS
(Forearm.last_write_t), p50/p99/max over the last `latency_window` samples,
stale events, resumes, late cycles (latency above one frame period).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np

from glovity.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)

STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass
class WrenchPathConfig:
    stale_after_s: float = 0.05  # no valid FT frame for this long => neutral
    watchdog_period_s: float = 0.01
    frame_period_s: float = 0.01  # FT300 stream period (100 Hz); a cycle slower than this is "late"
    gravity_in_sensor_mps2: tuple[float, float, float] = (0.0, 0.0, -STANDARD_GRAVITY_MPS2)
    latency_window: int = 6000  # 60 s at 100 Hz

    def validate(self) -> None:
        if not self.stale_after_s > 0 or not self.watchdog_period_s > 0 or not self.frame_period_s > 0:
            raise ConfigError("stale_after_s, watchdog_period_s and frame_period_s must be > 0")
        if self.watchdog_period_s > self.stale_after_s:
            raise ConfigError(
                f"watchdog_period_s ({self.watchdog_period_s}) must not exceed stale_after_s ({self.stale_after_s})"
            )
        if self.latency_window < 10:
            raise ConfigError("latency_window: must be >= 10")


class WrenchPath:
    """Wires one FT300 to one Forearm. Devices are injected (connected by the caller); start()/stop()."""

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
        self._watchdog: threading.Thread | None = None
        self._running = False
        self._last_sample_t: float | None = None
        self._arrivals: deque[float] = deque(maxlen=512)
        self._lat: deque[float] = deque(maxlen=self.config.latency_window)
        self.stale = False
        self.stale_events = 0
        self.resumes = 0
        self.samples = 0
        self.late_cycles = 0
        self.errors = 0
        self.saturated = 0
        self.missed_frames = 0
        self._last_seq: int | None = None
        self.fault: BaseException | None = None
        self.last_raw: np.ndarray | None = None
        self.last_wrench: np.ndarray | None = None
        self.last_target_deg: np.ndarray | None = None
        self.last_command_deg: np.ndarray | None = None
        self.last_neutral_t: float | None = None  # when the last stale-neutral command was written
        self.on_cycle: Callable[[dict], None] | None = None  # optional observer (CLI, bench)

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
        self.ft.add_listener(self._on_sample)
        self._watchdog = threading.Thread(target=self._watchdog_loop, name="wrench-watchdog", daemon=True)
        self._watchdog.start()

    def stop(self) -> None:
        """Detach from the FT stream and command neutral (the caller closes the devices)."""
        if not self._running:
            return
        self._running = False
        remove = getattr(self.ft, "remove_listener", None)
        if remove is not None:
            remove(self._on_sample)
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
            self._watchdog = None
        with self._lock:
            if self.fault is None and getattr(self.forearm, "torque_on", False):
                try:
                    self.forearm.go_neutral()
                except DeviceError as exc:
                    log.warning("wrench path: neutral on stop failed: %s", exc)

    # -- the cycle --------------------------------------------------------------
    def process(self, wrench_raw, t_arrival_s: float) -> np.ndarray | None:
        """One cycle for a valid sample; returns the commanded angles (None if the path is faulted)."""
        with self._lock:
            if self.fault is not None or not self._running:
                return None
            self._last_sample_t = t_arrival_s
            self._arrivals.append(t_arrival_s)
            if self.stale:
                self.stale = False
                self.resumes += 1
                if self.filter is not None:
                    self.filter.reset()
                self.forearm.restart_ramp()
                log.info("wrench path: FT stream resumed; ramping back from neutral")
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
                self._set_fault(exc)
                return None
        if self.on_cycle is not None:
            self.on_cycle({"t_s": t_arrival_s, "latency_s": lat})
        return cmd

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
            self._set_fault(exc)

    def _set_fault(self, exc: BaseException) -> None:
        if self.fault is None:
            self.fault = exc
            log.error("wrench path stopped: %s", exc)
        try:
            if getattr(self.forearm, "torque_on", False):
                self.forearm.go_neutral()
        except Exception:
            pass

    # -- watchdog -----------------------------------------------------------------
    def check_stale(self, now_s: float | None = None) -> bool:
        """Go to neutral if the stream is stale; returns whether it is stale (the watchdog calls this)."""
        now = self._clock() if now_s is None else now_s
        with self._lock:
            if self.fault is not None or self._last_sample_t is None:
                return self.stale
            if self.stale:
                # no samples, so no cycles: keep watching the servos' hardware status from here
                try:
                    self.forearm.service()
                except DeviceError as exc:
                    self._set_fault(exc)
                return True
            if now - self._last_sample_t <= self.config.stale_after_s:
                return False
            self.stale = True
            self.stale_events += 1
            try:
                self.forearm.go_neutral()
                self.last_neutral_t = self.forearm.last_write_t
            except DeviceError as exc:
                self.fault = exc
                log.error("wrench path: cannot command neutral on a stale stream: %s", exc)
                return True
            log.warning(
                "wrench path: no valid FT frame for %.0f ms; servos to neutral", 1000 * (now - self._last_sample_t)
            )
            return True

    def _watchdog_loop(self) -> None:
        period = self.config.watchdog_period_s
        while not self._stop.wait(period):
            try:
                self.check_stale()
            except Exception:  # pragma: no cover - keep watching
                log.exception("wrench watchdog failed")

    # -- stats ----------------------------------------------------------------------
    @property
    def last_sample_t(self) -> float | None:
        return self._last_sample_t

    def latencies_s(self) -> np.ndarray:
        with self._lock:
            return np.array(self._lat, dtype=float)

    def stats(self) -> dict:
        now = self._clock()
        with self._lock:
            lat = np.array(self._lat, dtype=float)
            arr = [t for t in self._arrivals if now - t <= 1.0]
        rate = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) >= 2 and arr[-1] > arr[0] else 0.0

        def ms(q):
            return float(np.percentile(lat, q) * 1000.0) if lat.size else None

        def vec(v):
            return None if v is None else [round(float(x), 4) for x in v]

        return {
            "samples": self.samples,
            "rate_hz": round(rate, 2),
            "latency_p50_ms": ms(50),
            "latency_p99_ms": ms(99),
            "latency_max_ms": float(lat.max() * 1000.0) if lat.size else None,
            "late_cycles": self.late_cycles,
            "stale": self.stale,
            "stale_events": self.stale_events,
            "resumes": self.resumes,
            "errors": self.errors,
            "saturated": self.saturated,
            "missed_frames": self.missed_frames,
            "fault": None if self.fault is None else str(self.fault),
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
