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

Faults (the hand's `Health`, `glovity.devices.health`), each putting only the hand
path in its safe state: the hand holds its last safe command and the path turns the
glove's ERMs off while the health is not OK.

- A failed transaction (no reply that answers the request, a bad checksum, a NAK):
  STALE at once; writes then repeat the last command written (new targets wait)
  until a transaction succeeds (OK). ``max_consecutive_failures`` in a row: LOST.
- The port fails (`RH56PortLost`: adapter unplugged): LOST at once.
- While LOST the bus thread reopens the same path every ``reconnect_interval_s``
  (when the port was lost) and probes the hand; when it answers, the setup hooks
  (`add_setup`: SPEED_SET and FORCE_SET, which a power-cycled hand forgets) are
  written again, the next command is ramped from the measured angles over
  ``ramp_s``, and the health is OK again (``recoveries`` + 1).
- ERROR bits: FAULT, and the bus holds the last command it wrote before the fault
  (new commands are ignored) until `clear_fault()`; it does not clear by itself.
- An unexpected exception on the bus thread (a bug) is a FAULT naming it, never a
  silently dead thread.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Sequence

from glovity.config import bounded, check_fields
from glovity.devices.health import LinkState
from glovity.devices.rh56 import codec as c
from glovity.devices.rh56.driver import RH56, RH56Error, RH56PortLost
from glovity.errors import ConfigError, DeviceBusy, DeviceNotFound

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
    idle_period_s: float = bounded(0.025, 0.001, 1.0, "s")
    # Between glove frames, add reads while they fit before the next predicted frame
    # (more force reads; a frame earlier than the margin allows waits for one in flight).
    fill_idle_reads: bool = False
    # After a write, a read is deferred if it would not end (with the margins below)
    # before the next glove frame, but never for longer than this (so reads keep
    # >= 1 / max_read_gap_s).
    max_read_gap_s: float = bounded(0.02, 0.001, 1.0, "s")
    # A read after a write must end this long, plus the `early_quantile` of how early
    # recent frames came against the prediction, before the next frame is predicted.
    read_margin_s: float = bounded(0.0003, 0.0, 0.05, "s")
    early_quantile: float = bounded(0.99, 0.5, 1.0)
    # Frames the glove clock's offset (min of arrival - device time) is taken over.
    clock_window: int = bounded(200, 8, 10_000, "frames")
    # When the bus thread is idle, command() writes ANGLE_SET on the caller's thread (the
    # glove reader) instead of waking the bus thread: no thread wake-up in the latency,
    # but the caller is blocked for the write and its ack (~2.5 ms at 115 200 bps).
    write_on_caller: bool = True
    # One read per cycle, taken in turn: forces every other cycle. Must read "forces"
    # (haptics) and "error" (faults are only seen there).
    read_pattern: tuple[str, ...] = ("forces", "angles", "forces", "status", "forces", "error")
    # First command, and the first after the hand came back: move from the measured angles
    # to the target over this time (0: no host ramp; the hand's SPEED_SET still limits it).
    ramp_s: float = bounded(1.0, 0.0, 10.0, "s")
    # Consecutive failed transactions after which the hand counts as lost.
    max_consecutive_failures: int = bounded(5, 1, 50)
    # While lost: how often the same path is reopened and the hand probed.
    reconnect_interval_s: float = bounded(0.1, 0.01, 2.0, "s")

    def validate(self) -> None:
        check_fields(self)
        if not self.read_pattern:
            raise ConfigError("read_pattern: must not be empty")
        for r in self.read_pattern:
            if r not in READS:
                raise ConfigError(f"read_pattern: {r!r} is not one of {', '.join(READS)}")
        for needed, why in (("forces", "the haptics need the forces"), ("error", "faults are only seen there")):
            if needed not in self.read_pattern:
                raise ConfigError(f"read_pattern: must include {needed!r} ({why})")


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
    lost: bool  # the port failed or too many consecutive failures; the bus is reconnecting
    fault: str | None  # why the hand is not OK now (names port, id, fix); None when OK
    health: str = "ok"  # the hand's health state (glovity.devices.health.LinkState value)


class _Rate:
    """Event times for a rate; marked by the I/O threads, read by anyone (hence the lock)."""

    def __init__(self, window: int = 400):
        self._t: collections.deque = collections.deque(maxlen=window)
        self._lock = threading.Lock()
        self.count = 0

    def mark(self, t: float) -> None:
        with self._lock:
            self._t.append(t)
            self.count += 1

    @property
    def last(self) -> float | None:
        with self._lock:
            return self._t[-1] if self._t else None

    def hz(self, now: float, span_s: float = 2.0) -> float:
        with self._lock:
            times = tuple(self._t)
        recent = [x for x in times if now - x <= span_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(1e-9, recent[-1] - recent[0])


@dataclass
class _State:
    """Everything the bus threads write and others read; guarded by HandBus._st_lock."""

    angles: tuple[int, ...] | None = None
    forces_g: tuple[int, ...] | None = None
    status: tuple[int, ...] | None = None
    error: tuple[int, ...] | None = None
    t_forces_s: float | None = None
    t_ok_s: float | None = None
    commanded: tuple[int, ...] | None = None
    holding: bool = False
    lost: bool = False
    fault: str | None = None  # the ERROR-bits message while holding
    failures: int = 0
    t_lost_s: float | None = None
    recoveries_s: list = field(default_factory=list)  # how long each loss lasted until OK again
    counters: collections.Counter = field(default_factory=collections.Counter)


class HandBus:
    """Runs the RH56 bus on a thread: write every cycle, interleave reads, measure rates, survive faults."""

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
        self._st_lock = threading.Lock()
        self._st = _State()
        self._listeners: list[Callable[[HandFeedback], None]] = []
        self._write_listeners: list[Callable[[float | None, float, tuple[int, ...]], None]] = []
        self._setup: list[Callable[[RH56], None]] = []
        self._ramp_from: tuple[float, ...] | None = None
        self._ramp_t0: float | None = None
        self._writes = _Rate()
        self._force_reads = _Rate()
        self._t_start: float | None = None
        self._clear_requested = False
        # glove frame arrival (source time) -> ANGLE_SET bytes handed to the port, seconds
        self._latencies_s: collections.deque = collections.deque(maxlen=latency_samples)
        # command() call -> those bytes: the part spent waiting for the bus thread / a read in flight
        self._bus_wait_s: collections.deque = collections.deque(maxlen=latency_samples)
        # what the bus was doing when each of those commands came: "read", "write", "clear" or ""
        self._bus_wait_during: collections.deque = collections.deque(maxlen=latency_samples)
        self._target_cmd_t: float | None = None
        self._target_during = ""
        # (device_t_s, host_t_s) of every command since the bus thread last looked
        self._frames: list[tuple[float, float]] = []
        self.clock = FrameClock(self.config.clock_window, self.config.early_quantile, self.config.read_margin_s)

    @property
    def health(self):
        """The hand's `Health` (owned by the RH56 driver, moved by this bus)."""
        return self.hand.health

    # -- control ------------------------------------------------------------------
    def add_setup(self, fn: Callable[[RH56], None]) -> None:
        """fn(hand) runs in start() and again after every reconnect, before commands are followed:
        for the settings a power-cycled hand forgets (SPEED_SET, FORCE_SET). Add before start()."""
        self._setup.append(fn)

    def start(self) -> None:
        if self._thread is not None:
            return
        if not self.hand.is_connected:
            self.hand.connect()
        angles = self.hand.probe(self.hand.read_angles)
        for fn in self._setup:
            fn(self.hand)
        now = time.monotonic()
        with self._st_lock:
            self._ramp_from = tuple(float(a) for a in angles)
            self._ramp_t0 = None
            self._st.angles = tuple(int(a) for a in angles)
            self._st.t_ok_s = now
        self._t_start = now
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
        """Set the newest target (6 values 0..1000, clamped on write; NaN leaves a DOF as it is); wakes the bus.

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
                with self._st_lock:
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
            with self._st_lock:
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

    def remove_listener(self, fn: Callable[[HandFeedback], None]) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def add_write_listener(self, fn: Callable[[float | None, float, tuple[int, ...]], None]) -> None:
        """fn(source_t_s, tx_t_s, written) after every ANGLE_SET write, on the thread that wrote it: the
        arrival of the glove frame it carries (None for a keep-alive or a held repeat), when its bytes
        were handed to the port, and the values written. Keep it short (the runtime's latency meter)."""
        self._write_listeners.append(fn)

    def remove_write_listener(self, fn) -> None:
        if fn in self._write_listeners:
            self._write_listeners.remove(fn)

    def restart_ramp(self) -> None:
        """Ramp the next commands from the last angles written (else measured) over `ramp_s`: a path
        that resumes after its input was stale moves the hand from where it is, never with a jump."""
        with self._st_lock:
            start = self._st.commanded or self._st.angles
            if start is not None:
                self._ramp_from = tuple(float(a) for a in start)
                self._ramp_t0 = None

    # -- reading (any thread) -----------------------------------------------------
    def feedback(self) -> HandFeedback:
        snap = self.hand.health.snapshot()
        problem = snap.message if snap.state in (LinkState.STALE, LinkState.LOST, LinkState.FAULT) else None
        with self._st_lock:
            s = self._st
            return HandFeedback(
                s.angles,
                s.forces_g,
                s.status,
                s.error,
                s.t_forces_s,
                s.t_ok_s,
                s.commanded,
                s.holding,
                s.lost,
                problem or None,
                snap.state.value,
            )

    def timing(self) -> dict[str, list]:
        """Copies of the per-frame timing samples: ``latencies_s`` (glove frame arrival -> ANGLE_SET
        bytes), ``bus_wait_s`` (command() -> those bytes) and ``bus_wait_during`` (what the bus was
        doing when the command came: "read", "write" or "" for idle), index-aligned."""
        with self._st_lock:
            return {
                "latencies_s": list(self._latencies_s),
                "bus_wait_s": list(self._bus_wait_s),
                "bus_wait_during": list(self._bus_wait_during),
            }

    def clear_timing(self) -> None:
        with self._st_lock:
            self._latencies_s.clear()
            self._bus_wait_s.clear()
            self._bus_wait_during.clear()

    @property
    def stats(self) -> dict:
        now = time.monotonic()
        elapsed = now - self._t_start if self._t_start else 0.0
        snap = self.hand.health.snapshot()
        with self._st_lock:
            counters = dict(self._st.counters)
            rec = list(self._st.recoveries_s)
        writes, force_reads = self._writes.count, self._force_reads.count
        return {
            "writes": writes,
            "force_reads": force_reads,
            "write_hz": round(self._writes.hz(now), 1),
            "force_read_hz": round(self._force_reads.hz(now), 1),
            "mean_write_hz": round(writes / elapsed, 1) if elapsed else 0.0,
            "mean_force_read_hz": round(force_reads / elapsed, 1) if elapsed else 0.0,
            "frame_period_ms": (round(self.clock.period_s * 1e3, 3) if self.clock.period_s is not None else None),
            "early_margin_ms": round(self.clock.early_s * 1e3, 3),
            "health": snap.state.value,
            "losses": snap.losses,
            "recoveries": snap.recoveries,
            "last_recovery_s": round(rec[-1], 3) if rec else None,
            **counters,
            **{f"hand_{k}": v for k, v in self.hand.counters.items()},
        }

    # -- bus thread ---------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # a bug: say so in the health instead of dying silently
            log.exception("RH56 bus thread failed")
            with self._st_lock:
                self._st.lost = True
            self.hand.health.fault(
                f"{self.hand.where()}: the bus thread stopped on an internal error ({exc!r}). This is a bug; "
                f"please report it with the log. The hand holds its last command and the ERMs are off; "
                f"restart `glovity hand run`"
            )

    def _needs_recovery(self) -> bool:
        if not self.hand.is_connected:
            return True
        with self._st_lock:
            return self._st.lost

    def _loop(self) -> None:
        i = 0
        pattern = self.config.read_pattern
        last_read_t = 0.0
        while not self._stop.is_set():
            if self._needs_recovery():
                self._recover_once()
                continue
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
            if self._needs_recovery():  # a caller's write just lost the port
                with self._cond:
                    self._new = self._new or new
                    self._clear_requested = self._clear_requested or clear
                continue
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
                    with self._st_lock:
                        self._st.counters["reads_deferred"] += 1
                    continue
                if self._needs_recovery():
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
        last = self._writes.last
        return last is None or time.monotonic() - last >= self.config.idle_period_s

    _in_transaction = ""  # the kind of transaction on the wire, "" when idle
    _parked = False  # the bus thread waits for work (guarded by _cond)
    _claimed = False  # command() is writing on the caller's thread (guarded by _cond)
    _caller_wrote = False  # ... and has written; the bus thread places the read next

    def _do(self, fn, kind: str) -> None:
        st = self._st
        health = self.hand.health
        self._in_transaction = kind
        try:
            fn()
        except RH56PortLost as exc:  # the driver closed the port and marked the health LOST
            self._mark_lost(str(exc), already_reported=True)
        except RH56Error as exc:
            with self._st_lock:
                st.failures += 1
                st.counters[type(exc).__name__] += 1
                n = st.failures
            if n >= self.config.max_consecutive_failures:
                self._mark_lost(
                    f"{exc} ({n} failed transactions in a row: the hand stopped answering. The hand path is "
                    f"safe (the hand holds its last command, the glove's ERMs are off) and resumes when the "
                    f"hand answers again)"
                )
            else:
                if health.state is LinkState.OK:
                    health.stale(str(exc))  # the path goes safe now; a good transaction makes it OK again
                log.debug("%s", exc)
        else:
            now = time.monotonic()
            with self._st_lock:
                st.failures = 0
                st.t_ok_s = now
            if health.state is LinkState.STALE:
                health.ok()
        finally:
            self._in_transaction = ""

    def _mark_lost(self, message: str, already_reported: bool = False) -> None:
        with self._st_lock:
            first = not self._st.lost
            if first:
                self._st.lost = True
                self._st.t_lost_s = time.monotonic()
                self._st.counters["losses"] += 1
        if not already_reported:
            self.hand.health.lost(message)
        if first:
            log.error("%s", message)

    def _recover_once(self) -> None:
        """One attempt to get the hand back on the same path; waits between attempts."""
        cfg, hand = self.config, self.hand
        if not hand.is_connected:
            try:
                hand.reopen(mark_ok=False)
            except DeviceBusy as exc:  # someone else took the path meanwhile: say who
                hand.health.lost(f"{hand.where()}: the hand is lost and its port was taken: {exc}")
                self._stop.wait(cfg.reconnect_interval_s)
                return
            except (DeviceNotFound, RH56Error):
                self._stop.wait(cfg.reconnect_interval_s)
                return
            with self._st_lock:
                self._st.counters["reopens"] += 1
        try:
            angles = hand.read_angles()
            for fn in self._setup:
                fn(hand)
            errors = hand.read_error()
        except RH56Error:
            self._stop.wait(cfg.reconnect_interval_s)
            return
        now = time.monotonic()
        with self._st_lock:
            st = self._st
            down_s = now - st.t_lost_s if st.t_lost_s is not None else 0.0
            st.lost = False
            st.failures = 0
            st.angles = tuple(angles)
            st.error = tuple(errors)
            st.t_ok_s = now
            st.recoveries_s.append(down_s)
            st.counters["recoveries"] += 1
            # The hand may have moved or been power-cycled: ramp from where it is now.
            self._ramp_from = tuple(float(a) for a in angles)
            self._ramp_t0 = None
            holding = st.holding
            held_msg = st.fault
        if holding:
            hand.health.fault(held_msg or "")
        elif any(errors):
            self._hold(errors)
        else:
            hand.health.ok()
        log.warning("%s answers again after %.2f s; following commands again", hand.where(), down_s)

    def _hold(self, errors: Sequence[int]) -> None:
        exc = self.hand.fault_error(errors)
        with self._st_lock:
            self._st.holding = True
            self._st.fault = str(exc)
            self._st.counters["faults"] += 1
        self.hand.health.fault(str(exc))
        log.error("%s", exc)

    def _clear(self) -> None:
        self.hand.clear_error()
        with self._st_lock:
            st = self._st
            st.holding = False
            st.fault = None
            st.error = None
            lost = st.lost
        if not lost:
            self.hand.health.ok()
        log.info("RH56 on %s: errors cleared, following commands again", self.hand.port)

    def _write(
        self, target: tuple[float, ...], src_t: float | None, cmd_t: float | None = None, during: str = ""
    ) -> None:
        st = self._st
        with self._st_lock:
            # While the hand is not OK (a fault holds, or the last transaction failed) the last
            # command written is repeated: new targets wait until the hand answers again.
            hold = st.holding or st.failures > 0
            if hold:
                if st.commanded is None:
                    return  # faulted before any command: send nothing
                out = st.commanded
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
        with self._st_lock:
            st.commanded = written
            if src_t is not None and tx is not None:
                self._latencies_s.append(tx - src_t)
                if cmd_t is not None:
                    self._bus_wait_s.append(tx - cmd_t)
                    self._bus_wait_during.append(during)
        self._writes.mark(tx)
        for fn in self._write_listeners:
            try:
                fn(src_t, tx, written)
            except Exception:  # a listener must not stop the bus
                log.exception("hand write listener failed")

    def _read(self, what: str) -> None:
        st = self._st
        values = self.hand.read_register(READS[what])
        now = time.monotonic()
        if what == "forces":
            with self._st_lock:
                st.forces_g = values
                st.t_forces_s = now
            self._force_reads.mark(now)
            fb = self.feedback()
            for fn in list(self._listeners):
                try:
                    fn(fb)
                except Exception:  # a listener must not stop the bus
                    log.exception("hand feedback listener failed")
            return
        with self._st_lock:
            if what == "angles":
                st.angles = values
            elif what == "status":
                st.status = values
            elif what == "error":
                st.error = values
            new_fault = what == "error" and any(values) and not st.holding
        if new_fault:
            self._hold(values)
