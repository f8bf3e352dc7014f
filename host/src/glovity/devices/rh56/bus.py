"""The RH56 bus scheduler (`HandBus`) and the glove-clock read placement (`FrameClock`).

`HandBus` runs the bus on its own thread: every cycle writes ANGLE_SET (the
newest command, or the held one) and then one read from a rotation in which
FORCE_ACT is every other read and ANGLE_ACT / STATUS / ERROR share the rest.
At 115 200 bps a 6-angle write is 1.74 ms + 0.78 ms ack and a force read
0.78 ms + 1.74 ms (devices.md 6.2 and 13), so a cycle is about 5 ms on the
wire: 200 writes/s and 100 force reads/s at most.

A cycle starts as soon as a new command arrives and at least every
``idle_period_s`` otherwise. When the bus thread is idle, `command()` writes
ANGLE_SET itself, on the caller's (glove reader's) thread, so a frame's bytes
go out without waiting for another thread to be scheduled
(``write_on_caller``; the caller is then busy for the write and its ack,
about 2.5 ms), and the bus thread places the read after it. `FrameClock`
predicts the next glove frame's arrival from the glove's own sample clock
(``device_t_s``) and tracks how early frames come against that prediction:
after a write, the read is started only if it ends ``read_margin_s`` plus
that early-arrival quantile before the predicted arrival, and is deferred
otherwise, but never for longer than ``max_read_gap_s``. At the glove's
default 100 Hz that gives 100 writes/s and 44-50 force reads/s; at 200 Hz,
200 writes/s and 20-25 force reads/s. ``fill_idle_reads`` adds reads between
frames where they fit the same rule (off by default).

ERROR bits make `HandBus` hold the last command it wrote before the fault
(new commands are ignored) until `clear_fault()`.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Sequence

from glovity.devices.rh56 import codec as c
from glovity.devices.rh56.driver import RH56, RH56Error
from glovity.errors import ConfigError

log = logging.getLogger(__name__)
READS = {"forces": c.FORCE_ACT, "angles": c.ANGLE_ACT, "status": c.STATUS, "error": c.ERROR}


class FrameClock:
    """Predicts the host arrival of the next glove frame from the glove's own sample clock.

    Pure bookkeeping, no clock reads: fed ``(device_t_s, host_t_s)`` for every
    frame (the glove's unwrapped sampling time and the host's arrival time,
    both in seconds). The glove samples on a fixed grid, so the next frame's
    sampling time is the grid point after the newest one; its arrival is that
    plus the transport offset, taken as the minimum of ``host - device`` over
    the last ``window`` frames (the fastest transport seen, so a late frame
    does not push the prediction late). The grid point is the earliest of
    ``D_j + n * period`` over the last few frames, so one late sample does not
    shift it either. How early each frame came against its prediction is kept,
    and `read_fits` asks a read to end ``margin_s`` plus the ``early_quantile``
    of those before the prediction.
    """

    _GRID_FRAMES = 8  # recent frames the grid point is taken from
    _MAX_GAP_S = 1.0  # a longer silence (or a device clock step back): start over

    def __init__(
        self, window: int = 200, early_quantile: float = 0.99, margin_s: float = 0.0003, early_window: int = 500
    ):
        self.window = window
        self.early_quantile = early_quantile
        self.margin_s = margin_s
        self._offsets: collections.deque = collections.deque(maxlen=window)
        self._deltas: collections.deque = collections.deque(maxlen=64)
        self._recent: collections.deque = collections.deque(maxlen=self._GRID_FRAMES)
        self._early: collections.deque = collections.deque(maxlen=early_window)
        self.period_s: float | None = None
        self.offset_s: float | None = None
        self.early_s = 0.0  # the early_quantile of recent early arrivals
        self._since_quantile = 0
        self.frames = 0

    def reset(self) -> None:
        for d in (self._offsets, self._deltas, self._recent, self._early):
            d.clear()
        self.period_s = self.offset_s = None
        self.early_s = 0.0

    def note_frame(self, device_t_s: float, host_t_s: float) -> None:
        if self._recent:
            dt = device_t_s - self._recent[-1]
            if not 0.0 < dt <= self._MAX_GAP_S:
                self.reset()
            else:
                predicted = self.next_arrival_s()
                if predicted is not None:
                    # predicted was for the frame after the newest; a gap of n periods moves it on
                    n = max(1, round(dt / self.period_s))
                    predicted += (n - 1) * self.period_s
                    self._early.append(max(0.0, predicted - host_t_s))
                    self._since_quantile += 1
                    if self._since_quantile >= 20 or len(self._early) < 20:
                        self._since_quantile = 0
                        srt = sorted(self._early)
                        self.early_s = srt[min(len(srt) - 1, int(self.early_quantile * len(srt)))]
                self._deltas.append(dt)
                srt = sorted(self._deltas)
                self.period_s = srt[len(srt) // 2]
        self._recent.append(device_t_s)
        self._offsets.append(host_t_s - device_t_s)
        self.offset_s = min(self._offsets)
        self.frames += 1

    def next_arrival_s(self) -> float | None:
        """Earliest expected host arrival of the frame after the newest, or None if unknown."""
        if self.period_s is None or self.offset_s is None or not self._recent:
            return None
        p = self.period_s
        last = self._recent[-1]
        grid = min(d + (round((last - d) / p) + 1) * p for d in self._recent)
        return grid + self.offset_s

    def read_fits(self, now_s: float, read_s: float) -> bool:
        """True if a read of `read_s` started at `now_s` ends before the next frame (with margin).

        Unknown timing (fewer than two frames) counts as room; an overdue frame does not.
        """
        nxt = self.next_arrival_s()
        if nxt is None:
            return True
        return now_s + read_s + self.margin_s + self.early_s < nxt


@dataclass
class HandBusConfig:
    # Write at least this often when no new command arrives (keep-alive cycle);
    # longer than a glove period so keep-alive cycles do not delay glove frames.
    idle_period_s: float = 0.025
    # Between glove frames, add reads while they fit before the next predicted frame
    # (more force reads; a frame earlier than the margin allows waits for one in flight).
    fill_idle_reads: bool = False
    # After a write, a read is deferred if it would not end (with the margins below)
    # before the next glove frame, but never for longer than this (so reads keep
    # >= 1 / max_read_gap_s).
    max_read_gap_s: float = 0.02
    # A read after a write must end this long, plus the `early_quantile` of how early
    # recent frames came against the prediction, before the next frame is predicted.
    read_margin_s: float = 0.0003
    early_quantile: float = 0.99
    # Frames the glove clock's offset (min of arrival - device time) is taken over.
    clock_window: int = 200
    # When the bus thread is idle, command() writes ANGLE_SET on the caller's thread (the
    # glove reader) instead of waking the bus thread: no thread wake-up in the latency,
    # but the caller is blocked for the write and its ack (~2.5 ms at 115 200 bps).
    write_on_caller: bool = True
    # One read per cycle, taken in turn: forces every other cycle.
    read_pattern: tuple[str, ...] = ("forces", "angles", "forces", "status", "forces", "error")
    # First command: move from the measured angles to the target over this time.
    ramp_s: float = 1.0
    # Consecutive failed transactions after which the hand counts as lost.
    max_consecutive_failures: int = 5

    def validate(self) -> None:
        if not 0.001 <= self.idle_period_s <= 1.0:
            raise ConfigError(f"idle_period_s: {self.idle_period_s} out of 0.001..1")
        if not 0.0 < self.max_read_gap_s <= 1.0:
            raise ConfigError(f"max_read_gap_s: {self.max_read_gap_s} out of 0..1")
        if not 0.0 <= self.read_margin_s <= 0.05:
            raise ConfigError(f"read_margin_s: {self.read_margin_s} out of 0..0.05")
        if not 0.5 <= self.early_quantile <= 1.0:
            raise ConfigError(f"early_quantile: {self.early_quantile} out of 0.5..1")
        if not 8 <= self.clock_window <= 10_000:
            raise ConfigError(f"clock_window: {self.clock_window} out of 8..10000")
        if not self.read_pattern:
            raise ConfigError("read_pattern: must not be empty")
        for r in self.read_pattern:
            if r not in READS:
                raise ConfigError(f"read_pattern: {r!r} is not one of {', '.join(READS)}")
        if self.ramp_s < 0:
            raise ConfigError("ramp_s: must be >= 0")
        if self.max_consecutive_failures < 1:
            raise ConfigError("max_consecutive_failures: must be >= 1")


@dataclass(frozen=True)
class HandFeedback:
    angles: tuple[int, ...] | None
    forces_g: tuple[int, ...] | None
    status: tuple[int, ...] | None
    error: tuple[int, ...] | None
    t_forces_s: float | None  # time.monotonic() of the last good force read
    t_ok_s: float | None  # last successful transaction of any kind
    commanded: tuple[int, ...] | None  # last ANGLE_SET written
    holding: bool  # a fault froze the command
    lost: bool  # too many consecutive failures
    fault: str | None  # the last fault message (names port, id, fix)


class _Rate:
    def __init__(self, window: int = 400):
        self.t = collections.deque(maxlen=window)
        self.count = 0

    def mark(self, t: float) -> None:
        self.t.append(t)
        self.count += 1

    def hz(self, now: float, span_s: float = 2.0) -> float:
        recent = [x for x in self.t if now - x <= span_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(1e-9, recent[-1] - recent[0])


@dataclass
class _State:
    angles: tuple[int, ...] | None = None
    forces_g: tuple[int, ...] | None = None
    status: tuple[int, ...] | None = None
    error: tuple[int, ...] | None = None
    t_forces_s: float | None = None
    t_ok_s: float | None = None
    commanded: tuple[int, ...] | None = None
    holding: bool = False
    lost: bool = False
    fault: str | None = None
    failures: int = 0
    counters: collections.Counter = field(default_factory=collections.Counter)


class HandBus:
    """Runs the RH56 bus on a thread: write every cycle, interleave reads, measure rates."""

    def __init__(self, hand: RH56, config: HandBusConfig | None = None, latency_samples: int = 200_000):
        self.hand = hand
        self.config = config or HandBusConfig()
        self.config.validate()
        self._cond = threading.Condition()
        self._target: tuple[float, ...] | None = None
        self._target_src_t: float | None = None
        self._new = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._st = _State()
        self._listeners: list[Callable[[HandFeedback], None]] = []
        self._ramp_from: tuple[float, ...] | None = None
        self._ramp_t0: float | None = None
        self._writes = _Rate()
        self._force_reads = _Rate()
        self._t_start: float | None = None
        self._clear_requested = False
        # glove frame arrival (source time) -> ANGLE_SET bytes handed to the port, seconds
        self.latencies_s: collections.deque = collections.deque(maxlen=latency_samples)
        # command() call -> those bytes: the part spent waiting for the bus thread / a read in flight
        self.bus_wait_s: collections.deque = collections.deque(maxlen=latency_samples)
        # what the bus was doing when each of those commands came: "read", "write", "clear" or ""
        self.bus_wait_during: collections.deque = collections.deque(maxlen=latency_samples)
        self._target_cmd_t: float | None = None
        self._target_during = ""
        # (device_t_s, host_t_s) of every command since the bus thread last looked
        self._frames: list[tuple[float, float]] = []
        self.clock = FrameClock(self.config.clock_window, self.config.early_quantile, self.config.read_margin_s)

    # -- control ------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        if not self.hand.is_connected:
            self.hand.connect()
        self._ramp_from = tuple(float(a) for a in self.hand.read_angles())
        self._st.angles = tuple(int(a) for a in self._ramp_from)
        self._st.t_ok_s = time.monotonic()
        self._t_start = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rh56-bus", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
            deadline = time.monotonic() + 2.0
            while self._claimed and time.monotonic() < deadline:
                self._cond.wait(0.05)  # a write on a caller's thread finishes first
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> HandBus:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def command(
        self, angles: Sequence[float], source_t_s: float | None = None, device_t_s: float | None = None
    ) -> None:
        """Set the newest target (6 values 0..1000, clamped on write); wakes the bus.

        `source_t_s` is the glove frame's host arrival (time.monotonic), `device_t_s`
        the glove's own sampling time of it: with both, reads are placed between
        frames by `FrameClock`; with only `source_t_s` the arrivals stand in for it.
        """
        if len(angles) != c.N_DOF:
            raise ValueError(f"RH56 command needs {c.N_DOF} angles, got {len(angles)}")
        with self._cond:
            self._target = tuple(float(a) for a in angles)
            self._target_src_t = source_t_s
            self._target_cmd_t = time.monotonic()
            if source_t_s is not None and len(self._frames) < 1000:
                self._frames.append((source_t_s if device_t_s is None else device_t_s, source_t_s))
            self._target_during = self._in_transaction
            if self._in_transaction:
                self._st.counters["commands_during_transaction"] += 1
                self._st.counters[f"commands_during_{self._in_transaction}"] += 1
            if not (
                self.config.write_on_caller
                and self._parked
                and not self._claimed
                and not self._clear_requested
                and not self._stop.is_set()
            ):
                self._new = True
                self._cond.notify()
                return
            # The bus thread is parked: write on this thread, with no thread hand-off.
            self._claimed = True
            self._st.counters["caller_writes"] += 1
            target, src_t, cmd_t = self._target, source_t_s, self._target_cmd_t
        try:
            self._do(lambda: self._write(target, src_t, cmd_t, ""), "write")
        finally:
            with self._cond:
                self._claimed = False
                self._caller_wrote = True  # the bus thread notes the frame and places the read
                self._cond.notify()

    def clear_fault(self) -> None:
        """Ask the bus thread to write CLEAR_ERROR and resume following commands."""
        with self._cond:
            self._clear_requested = True
            self._cond.notify()

    def add_listener(self, fn: Callable[[HandFeedback], None]) -> None:
        """Called on the bus thread after every good force read."""
        self._listeners.append(fn)

    def feedback(self) -> HandFeedback:
        s = self._st
        return HandFeedback(
            s.angles, s.forces_g, s.status, s.error, s.t_forces_s, s.t_ok_s, s.commanded, s.holding, s.lost, s.fault
        )

    @property
    def stats(self) -> dict:
        now = time.monotonic()
        elapsed = now - self._t_start if self._t_start else 0.0
        return {
            "writes": self._writes.count,
            "force_reads": self._force_reads.count,
            "write_hz": round(self._writes.hz(now), 1),
            "force_read_hz": round(self._force_reads.hz(now), 1),
            "mean_write_hz": round(self._writes.count / elapsed, 1) if elapsed else 0.0,
            "mean_force_read_hz": round(self._force_reads.count / elapsed, 1) if elapsed else 0.0,
            "frame_period_ms": (round(self.clock.period_s * 1e3, 3) if self.clock.period_s is not None else None),
            "early_margin_ms": round(self.clock.early_s * 1e3, 3),
            **dict(self._st.counters),
            **{f"hand_{k}": v for k, v in self.hand.counters.items()},
        }

    # -- bus thread ---------------------------------------------------------------
    def _run(self) -> None:
        i = 0
        pattern = self.config.read_pattern
        last_read_t = 0.0
        while not self._stop.is_set():
            with self._cond:
                if (
                    not self._new
                    and not self._clear_requested
                    and not self._caller_wrote
                    and not (self.config.fill_idle_reads and self._room_for_a_read())
                ):
                    self._parked = True  # command() may write on its own thread meanwhile
                    self._cond.wait(self.config.idle_period_s)
                    self._parked = False
                while self._claimed and not self._stop.is_set():
                    self._cond.wait(0.05)  # a caller is writing: wait for it, then read
                if self._stop.is_set():
                    break
                caller_wrote, self._caller_wrote = self._caller_wrote, False
                new = self._new
                target, src_t, cmd_t = self._target, self._target_src_t, self._target_cmd_t
                during = self._target_during
                self._new = False
                frames, self._frames = self._frames, []
                clear = self._clear_requested
                self._clear_requested = False
            if clear:
                self._do(self._clear, "clear")
            if new or caller_wrote or (target is not None and self._idle_write_due()):
                if new or not caller_wrote:
                    self._do(  # the lambda runs at once, inside this iteration
                        lambda: self._write(target, src_t if new else None, cmd_t if new else None, during),  # noqa: B023
                        "write",
                    )
                for dev_t, host_t in frames:
                    self.clock.note_frame(dev_t, host_t)
                if (
                    (new or caller_wrote)
                    and not self._room_for_a_read()
                    and time.monotonic() - last_read_t < self.config.max_read_gap_s
                ):
                    # The next glove frame is due before a read would end: keep the bus free.
                    self._st.counters["reads_deferred"] += 1
                    continue
            t0 = time.monotonic()
            self._do(lambda: self._read(pattern[i % len(pattern)]), "read")  # noqa: B023 (runs at once)
            last_read_t = time.monotonic()
            self._read_s = 0.8 * self._read_s + 0.2 * (last_read_t - t0)
            i += 1

    # Reads are placed so that a new command does not wait for the bus (see FrameClock).
    _read_s = 0.0025  # EWMA of one read transaction

    def _room_for_a_read(self) -> bool:
        """True if a read started now ends, with margin, before the next glove frame."""
        return self.clock.read_fits(time.monotonic(), self._read_s)

    def _idle_write_due(self) -> bool:
        last = self._writes.t[-1] if self._writes.t else None
        return last is None or time.monotonic() - last >= self.config.idle_period_s

    _in_transaction = ""  # the kind of transaction on the wire, "" when idle
    _parked = False  # the bus thread waits for work (guarded by _cond)
    _claimed = False  # command() is writing on the caller's thread (guarded by _cond)
    _caller_wrote = False  # ... and has written; the bus thread places the read next

    def _do(self, fn, kind: str) -> None:
        st = self._st
        self._in_transaction = kind
        try:
            fn()
        except RH56Error as exc:
            st.failures += 1
            st.counters[type(exc).__name__] += 1
            st.fault = str(exc)
            if st.failures >= self.config.max_consecutive_failures and not st.lost:
                st.lost = True
                log.error("%s (%d failures in a row; hand considered lost)", exc, st.failures)
            else:
                log.debug("%s", exc)
        else:
            st.failures = 0
            st.t_ok_s = time.monotonic()
        finally:
            self._in_transaction = ""
        if not st.failures:
            if st.lost:
                st.lost = False
                log.warning("RH56 on %s answers again", self.hand.port)

    def _clear(self) -> None:
        self.hand.clear_error()
        st = self._st
        st.holding = False
        st.fault = None
        st.error = None
        log.info("RH56 on %s: errors cleared, following commands again", self.hand.port)

    def _write(
        self, target: tuple[float, ...], src_t: float | None, cmd_t: float | None = None, during: str = ""
    ) -> None:
        st = self._st
        if st.holding:
            if st.commanded is None:
                return  # faulted before any command: send nothing
            out = st.commanded  # hold the last safe command
            src_t = None
        else:
            now = time.monotonic()
            if self._ramp_t0 is None:
                self._ramp_t0 = now
            frac = 1.0 if self.config.ramp_s <= 0 else (now - self._ramp_t0) / self.config.ramp_s
            if frac < 1.0 and self._ramp_from is not None:
                out = tuple(a + (b - a) * max(0.0, frac) for a, b in zip(self._ramp_from, target))
            else:
                out = target
        written = self.hand.set_angles(out)
        tx = self.hand.last_tx_t_s
        st.commanded = written
        self._writes.mark(tx)
        if src_t is not None and tx is not None:
            self.latencies_s.append(tx - src_t)
            if cmd_t is not None:
                self.bus_wait_s.append(tx - cmd_t)
                self.bus_wait_during.append(during)

    def _read(self, what: str) -> None:
        st = self._st
        values = self.hand.read_register(READS[what])
        now = time.monotonic()
        if what == "forces":
            st.forces_g = values
            st.t_forces_s = now
            self._force_reads.mark(now)
            fb = self.feedback()
            for fn in self._listeners:
                try:
                    fn(fb)
                except Exception:  # a listener must not stop the bus
                    log.exception("hand feedback listener failed")
        elif what == "angles":
            st.angles = values
        elif what == "status":
            st.status = values
        elif what == "error":
            st.error = values
            if any(values) and not st.holding:
                st.holding = True
                exc = self.hand.fault_error(values)
                st.fault = str(exc)
                st.counters["faults"] += 1
                log.error("%s", exc)
