"""The recorder: streams appended from device threads, written by the recorder's own thread.

    rec = Recorder(RecorderConfig(out_dir="data/pageflip", task="page_flip"))
    rec.open()                                   # creates or repairs DIR, starts the writer thread
    ft = rec.stream("ft", schema.ft())           # once per stream, while no episode is open
    ...                                          # device threads, for every sample:
    ft.append(sample.t_s, (*raw, *compensated))  # never blocks; False when not recording or dropped
    rec.start_episode()
    report = rec.save_episode(success=True)      # or rec.discard_episode()
    rec.close()                                  # quit (an open episode is discarded)

`Stream.append` is the only call on a control path: it checks a flag, the length of
the stream's bounded deque and appends a reference (thread-safe in CPython, no lock).
A full deque drops the sample and counts it; the episode's quality report shows it.
Values are converted, checked and written on the writer thread; the recorder keeps
a reference to what it is given, so pass a fresh tuple or array (as the drivers do)
and do not change it afterwards.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from glovity import priority
from glovity.errors import ConfigError, GlovityError
from glovity.record import staging as stg
from glovity.record.quality import QualityConfig, assess
from glovity.record.resample import build_table
from glovity.record.schema import PAPER_ALIASES, StreamSchema, table_key, table_shape
from glovity.record.store import DatasetWriter

log = logging.getLogger(__name__)

PAPER_TABLE_RATE_HZ = 150.0 / 13.0
WRITER_NICE = int(os.environ.get("GLOVITY_WRITER_NICE", "0"))  # the paper's page flip: 150 steps in about 13 s


class RecorderError(GlovityError):
    """A recorder call made in the wrong state, or a failure of the recorder's thread."""


@dataclass
class RecorderConfig:
    out_dir: str = ""  # the dataset directory (created; an existing dataset is appended to)
    task: str = ""  # default task name of the episodes
    table_rate_hz: float = PAPER_TABLE_RATE_HZ  # the fixed-rate table
    table_dtype: str = "float32"  # low-dim table columns (times are always float64)
    aliases: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(PAPER_ALIASES))
    queue_samples: int = 8192  # per low-dim stream: about 16 s at 500 Hz before a sample is dropped
    queue_frames: int = 60  # per image stream: 2 s of 30 fps frames
    # the writer wakes this often (and on every command): fewer, larger batches hold the GIL the control
    # threads need less often (bench_record.py); a SIGKILL loses at most this much of the open episode
    writer_period_s: float = 0.1
    end_grace_s: float = 0.05  # after save: samples stamped before the end may still arrive this long
    compressor: str = "default"  # low-dim arrays: "default" (Blosc lz4) or "disk" (Blosc zstd, bit shuffle)
    # camera frames: "none" (raw chunks, the least CPU in the control process) or "default"
    # (Blosc lz4, which encodes without the GIL: a rendered scene shrinks 5-10x, a noisy sensor
    # image about 5 %); bench_record.py measures both (BENCH_IMAGES=default)
    image_compressor: str = "none"
    recover_partial: bool = False  # on open: turn an episode cut off by a crash into a flagged episode
    # Linux: CPUs the writer thread may run on (None: any). Keep it off the control threads' CPUs:
    # it compresses and writes camera frames (27 MB/s at 640x480x30 fps).
    writer_cpus: tuple[int, ...] | None = None
    quality: QualityConfig = field(default_factory=QualityConfig)

    def validate(self) -> None:
        if not self.out_dir:
            raise ConfigError("out_dir: give the dataset directory")
        if not 0.1 <= self.table_rate_hz <= 1000.0:
            raise ConfigError(f"table_rate_hz: {self.table_rate_hz} out of 0.1..1000")
        if self.table_dtype not in ("float32", "float64"):
            raise ConfigError(f"table_dtype: must be 'float32' or 'float64', got {self.table_dtype!r}")
        if not 16 <= self.queue_samples <= 10_000_000:
            raise ConfigError(f"queue_samples: {self.queue_samples} out of 16..10000000")
        if not 2 <= self.queue_frames <= 10_000:
            raise ConfigError(f"queue_frames: {self.queue_frames} out of 2..10000")
        if not 0.001 <= self.writer_period_s <= 1.0:
            raise ConfigError(f"writer_period_s: {self.writer_period_s} out of 0.001..1")
        if not 0.0 <= self.end_grace_s <= 5.0:
            raise ConfigError(f"end_grace_s: {self.end_grace_s} out of 0..5")
        if self.compressor not in ("default", "disk"):
            raise ConfigError(f"compressor: must be 'default' or 'disk', got {self.compressor!r}")
        if self.image_compressor not in ("default", "none"):
            raise ConfigError(f"image_compressor: must be 'default' or 'none', got {self.image_compressor!r}")
        for alias, parts in self.aliases.items():
            if not parts or any("." not in p for p in parts):
                raise ConfigError(f"aliases.{alias}: expected a list of 'stream.field', got {list(parts)!r}")
        try:
            self.quality.validate()
        except ConfigError as exc:
            raise ConfigError(f"quality.{exc}") from exc

    def __post_init__(self) -> None:
        self.aliases = {k: tuple(v) for k, v in self.aliases.items()}


@dataclass(frozen=True)
class EpisodeReport:
    """What save_episode() returns (also stored as the episode's record in meta/.zattrs)."""

    index: int
    task: str
    duration_s: float
    steps: int
    quality: dict
    record: dict

    @property
    def flags(self) -> list[dict]:
        return self.quality["flags"]

    @property
    def ok(self) -> bool:
        return bool(self.quality["ok"])

    def flag_codes(self) -> set[str]:
        return {f["code"] for f in self.flags}

    def summary(self) -> str:
        flags = ", ".join(f"{f['code']}" + (f" {f['stream']}" if f["stream"] else "") for f in self.flags)
        return (
            f"episode {self.index}: {self.duration_s:.1f} s, {self.steps} steps, task {self.task!r}, "
            f"success {self.quality['success']}, " + (f"flags: {flags}" if flags else "no flags")
        )


class Stream:
    """A handle to one registered stream; `append` is safe from any thread and never blocks."""

    __slots__ = ("name", "schema", "_rec", "_q", "_cap", "_lock", "dropped", "source_dropped", "bad")

    def __init__(self, rec: Recorder, name: str, schema: StreamSchema, cap: int):
        self.name = name
        self.schema = schema
        self._rec = rec
        self._q: collections.deque = collections.deque()
        self._cap = cap
        self._lock = threading.Lock()  # only on the drop path
        self.dropped = 0  # samples refused because the queue was full (cumulative)
        self.source_dropped = 0  # frames the source reported lost (cumulative)
        self.bad = 0  # samples the writer could not store (wrong shape, non-finite time)

    def append(self, t_s: float, values: Any) -> bool:
        """Queue one sample stamped `t_s` (time.monotonic() seconds). False: not recording, or dropped."""
        if not self._rec._active:
            return False
        if len(self._q) >= self._cap:
            with self._lock:
                self.dropped += 1
            return False
        self._q.append((t_s, values))
        return True

    def note_dropped(self, n: int = 1) -> None:
        """The source lost n samples before they reached append (e.g. camera frames); counted in the report."""
        if self._rec._active:
            with self._lock:
                self.source_dropped += n

    @property
    def queued(self) -> int:
        return len(self._q)


@dataclass(frozen=True)
class _Written:
    """An image stream's index record: frame `i` of the episode is already a chunk file (image writer process)."""

    i: int
    seq: int


@dataclass
class _Cmd:
    kind: str
    args: dict
    done: threading.Event = dataclasses.field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None


@dataclass
class _Episode:
    staging: stg.StagingEpisode
    t_start_s: float
    t_end_s: float | None = None
    task: str = ""
    start_counts: dict[str, tuple[int, int, int]] = field(default_factory=dict)


class Recorder:
    """Episode lifecycle and the writer thread; see the module docstring for the call sequence."""

    def __init__(self, config: RecorderConfig):
        config.validate()
        self.config = config
        self.root = Path(config.out_dir)
        self._writer = DatasetWriter(self.root, config.compressor, config.image_compressor)
        self._streams: dict[str, Stream] = {}
        self._ctl = threading.Lock()  # serialises the lifecycle calls
        self._active = False  # read by Stream.append without a lock
        self._ep: _Episode | None = None
        self._cmds: queue.Queue[_Cmd] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._fatal: BaseException | None = None
        self._saved = 0
        self.last_report: EpisodeReport | None = None
        self.recovered: list[EpisodeReport] = []
        self.discarded_partials: list[str] = []
        self._sources: dict = {}  # image stream name -> ImageWriterProcess (stream(..., source=spec))

    # -- lifecycle -----------------------------------------------------------------------
    def open(self) -> Recorder:
        """Create or repair the dataset, deal with a partial episode, start the writer thread."""
        if self._thread is not None:
            raise RecorderError(f"the recorder for {self.root} is already open")
        self._writer.open()
        try:
            for partial in self._writer.repair():
                if self.config.recover_partial:
                    self.recovered.append(self._recover(partial))
                    log.warning("recovered an episode cut off by a crash: %s", self.recovered[-1].summary())
                else:
                    self.discarded_partials.append(stg.describe(partial))
                    log.warning(
                        "discarding an episode cut off by a crash: %s (open with recover_partial to keep it)",
                        stg.describe(partial),
                    )
                    stg.remove(partial)
        except BaseException:
            self._writer.close()
            raise
        self._saved = self._writer.n_episodes()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        return self

    def close(self, save_open_episode: bool = False) -> EpisodeReport | None:
        """Quit: an open episode is discarded (or saved); the writer thread ends; DIR is unlocked."""
        report = None
        if self._ep is not None:
            if save_open_episode:
                report = self.save_episode()
            else:
                self.discard_episode()
        if self._thread is not None:
            if self._thread.is_alive():
                self._call("quit")
                self._thread.join(timeout=10.0)
            self._thread = None
        for proc in self._sources.values():
            proc.close()
        self._sources = {}
        self._writer.close()
        return report

    def __enter__(self) -> Recorder:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- streams -------------------------------------------------------------------------
    def stream(self, name: str, schema: StreamSchema, source: dict | None = None) -> Stream:
        """Register a stream (once; a second call with the same schema returns the same handle).

        `source` (image streams): a camera spec (`cameras.camera_from_spec`: {"kind": "twin", "shm": ...},
        "opencv", "realsense") run by an image writer process of its own (record/image_writer.py): its
        frames are written there and never enter this process; do not append to such a stream.
        """
        if source is not None and schema.kind != "image":
            raise ConfigError(f"stream {name!r}: a camera source needs an image schema (schema.camera())")
        if not name.isidentifier():
            raise ConfigError(f"stream name must be an identifier, got {name!r}")
        schema.validate(name)
        with self._ctl:
            if name in self._streams:
                if self._streams[name].schema != schema:
                    raise RecorderError(f"stream {name!r} is already registered with another schema")
                return self._streams[name]
            if self._ep is not None:
                raise RecorderError(f"register stream {name!r} before starting an episode")
            cap = self.config.queue_frames if schema.kind == "image" else self.config.queue_samples
            s = Stream(self, name, schema, cap)
            if source is not None:
                self._sources = {**self._sources, name: self._start_source(s, source)}
            self._streams = {**self._streams, name: s}  # copy-on-write: the writer iterates a snapshot
            return s

    def _start_source(self, s: Stream, source: dict):
        from glovity.record.image_writer import ImageWriterProcess

        h, w, _ = s.schema.fields[0].shape
        spec = {**source, "width": w, "height": h, "fps": s.schema.rate_hz, "name": s.name}
        proc = ImageWriterProcess(
            s.name,
            spec,
            self.config.image_compressor,
            on_frame=lambda i, t, seq: s._q.append((t, _Written(i, seq))),  # index records only: never refused
            on_dropped=s.note_dropped,
        )
        proc.start()
        return proc

    @property
    def streams(self) -> dict[str, Stream]:
        return dict(self._streams)

    def table_columns(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """The table keys the registered streams produce -> (per-step shape, dtype)."""
        cols: dict[str, tuple[tuple[int, ...], str]] = {"t_s": ((), "float64"), "timestamp": ((), "float64")}
        refs = {}
        for name, s in self._streams.items():
            for f in s.schema.fields:
                if not f.table:
                    continue
                key = table_key(name, s.schema, f)
                if s.schema.kind == "image":
                    cols[key] = (f.shape, "uint8")
                else:
                    cols[key] = (table_shape(f), self.config.table_dtype)
                    refs[f"{name}.{f.name}"] = int(np.prod(table_shape(f)))
        for alias, parts in self.config.aliases.items():
            if all(p in refs for p in parts):
                cols[alias] = ((sum(refs[p] for p in parts),), self.config.table_dtype)
        return cols

    # -- episodes --------------------------------------------------------------------------
    @property
    def recording(self) -> bool:
        return self._ep is not None

    @property
    def episodes_saved(self) -> int:
        return self._saved

    def start_episode(self, task: str | None = None, meta: dict | None = None) -> None:
        """Start recording every registered stream (samples stamped from now on)."""
        with self._ctl:
            self._check_alive()
            if self._ep is not None:
                raise RecorderError("an episode is already being recorded: save or discard it first")
            if not self._streams:
                raise RecorderError("no streams registered: call recorder.stream(name, schema) first")
            self._writer.check_table(self.table_columns())
            ep: _Episode = self._call("start", task=self.config.task if task is None else task, meta=meta or {})
            ep.start_counts = {n: (s.dropped, s.source_dropped, s.bad) for n, s in self._streams.items()}
            self._ep = ep
            self._active = True
            # The episode starts once appends are accepted, so no sample stamped from here on is
            # refused; the writer leaves samples queued until it sees this time.
            ep.t_start_s = time.monotonic()
            for name, proc in self._sources.items():
                try:
                    proc.begin(str(ep.staging.frame_dir(name)), ep.t_start_s)
                except GlovityError as exc:  # a dead camera: no episode rather than one without it
                    self._active = False
                    self._ep = None
                    self._call("discard")
                    raise RecorderError(f"stream {name!r}: {exc}") from exc

    def save_episode(
        self,
        success: bool | None = None,
        meta: dict | None = None,
        progress: Callable[[int, int], None] | None = None,
        failure: str | None = None,
    ) -> EpisodeReport:
        """End the episode now, store it (blocks the caller, not the device threads) and return its report.

        `success`: the world's success detector (None: no detector); `failure`: its failure type (slipped,
        excessive force stop, ...), kept in the episode's meta and in the `unsuccessful` flag's detail.

        `progress(done, total)` is called (on the writer thread) while camera frames are copied into
        the table, for a live counter on long episodes.
        """
        with self._ctl:
            self._check_alive()
            ep = self._require_episode()
            ep.t_end_s = time.monotonic()  # samples stamped later are cut off at finalize
            time.sleep(self.config.end_grace_s)  # samples stamped before the end, still on their way
            for proc in self._sources.values():
                proc.end(ep.t_end_s)  # its frames stamped before the end are rendered and written first
            self._active = False
            try:
                self._writer.progress = progress
                meta = dict(meta or {})
                if failure is not None:
                    meta["failure"] = failure
                report: EpisodeReport = self._call("save", success=success, meta=meta)
            finally:
                self._writer.progress = None
                self._ep = None
            self._saved = report.index + 1
            self.last_report = report
            return report

    def discard_episode(self) -> None:
        with self._ctl:
            self._require_episode()
            for proc in self._sources.values():
                proc.end(time.monotonic(), wait_s=0.0)
            self._active = False
            try:
                self._call("discard")
            finally:
                self._ep = None

    def status(self) -> dict:
        """For a dashboard: episode count, whether recording, elapsed time, per-stream counts."""
        ep = self._ep
        now = time.monotonic()
        return {
            "dir": str(self.root),
            "episodes_saved": self._saved,
            "recording": ep is not None,
            "elapsed_s": (now - ep.t_start_s) if ep is not None else 0.0,
            "task": ep.task if ep is not None else self.config.task,
            "streams": {
                n: {
                    "queued": s.queued,
                    "dropped": s.dropped - (ep.start_counts.get(n, (0, 0, 0))[0] if ep else 0),
                    "written": ep.staging.counts.get(n, 0) if ep else 0,
                    **({"source_error": self._sources[n].error} if n in self._sources else {}),
                }
                for n, s in self._streams.items()
            },
            "writer_error": None if self._fatal is None else str(self._fatal),
        }

    # -- control -> writer -------------------------------------------------------------------
    def _require_episode(self) -> _Episode:
        if self._ep is None:
            raise RecorderError("no episode is being recorded: call start_episode() first")
        return self._ep

    def _check_alive(self) -> None:
        if self._thread is None:
            raise RecorderError("the recorder is not open: call open() first (or use it as a context manager)")
        if self._fatal is not None:
            raise RecorderError(f"the recorder's writer thread failed: {self._fatal}") from self._fatal

    def _call(self, kind: str, **args):
        cmd = _Cmd(kind, args)
        self._cmds.put(cmd)
        while not cmd.done.wait(1.0):
            if self._thread is None or not self._thread.is_alive():
                raise RecorderError(f"the recorder's writer thread is gone (while {kind})")
        if cmd.error is not None:
            if isinstance(cmd.error, GlovityError):
                raise cmd.error
            raise RecorderError(f"recorder {kind} failed: {cmd.error}") from cmd.error
        return cmd.result

    # -- the writer thread -------------------------------------------------------------------
    def _run(self) -> None:
        if self.config.writer_cpus:
            try:
                os.sched_setaffinity(threading.get_native_id(), set(self.config.writer_cpus))
            except (AttributeError, OSError) as exc:
                log.warning("recorder: cannot pin the writer thread to CPUs %s: %s", self.config.writer_cpus, exc)
        priority.background(WRITER_NICE, "recorder writer")  # never at the realtime rig's priority
        wep: _Episode | None = None
        while True:
            try:
                cmd = self._cmds.get(timeout=self.config.writer_period_s)
            except queue.Empty:
                cmd = None
            try:
                self._drain(wep)
            except Exception as exc:  # a disk error: stop accepting, report on the next call
                log.exception("recorder writer failed")
                self._fatal = exc
                self._active = False
            if cmd is None:
                continue
            try:
                if cmd.kind == "quit":
                    if wep is not None:
                        self._w_discard(wep)
                    cmd.done.set()
                    return
                if cmd.kind == "start":
                    wep = self._w_start(**cmd.args)
                    cmd.result = wep
                elif cmd.kind == "save":
                    self._drain(wep)
                    try:
                        cmd.result = self._w_save(wep, **cmd.args)
                    finally:
                        wep = None
                elif cmd.kind == "discard":
                    self._drain(None)
                    self._w_discard(wep)
                    wep = None
            except BaseException as exc:
                cmd.error = exc
            cmd.done.set()

    def _drain(self, ep: _Episode | None) -> None:
        """Move every queued sample into the episode's staging files (or drop them between episodes)."""
        if ep is not None and ep.t_start_s == np.inf:
            return  # start time not published yet: keep the samples queued
        for s in self._streams.values():
            q = s._q
            n = len(q)
            if not n:
                continue
            items = [q.popleft() for _ in range(n)]
            if ep is None:
                continue
            lo = ep.t_start_s
            hi = ep.t_end_s if ep.t_end_s is not None else np.inf
            if s.schema.kind == "image":
                self._write_frames(ep, s, items, lo, hi)
            else:
                self._write_rows(ep, s, items, lo, hi)
        # nothing to flush: the staging files are unbuffered, every append is in the OS (survives a SIGKILL)

    def _write_rows(self, ep: _Episode, s: Stream, items: list, lo: float, hi: float) -> None:
        # One batch, a fixed number of numpy calls whatever its length: this thread holds the GIL the
        # control threads need, and per-sample conversion held it for ~0.1-1 ms per wake (bench_record.py)
        w = s.schema.width
        n = len(items)
        try:
            t = np.array([it[0] for it in items], dtype=np.float64)
            vals = np.array([it[1] for it in items], dtype=np.float64)
            if t.shape != (n,) or vals.size != n * w:
                raise ValueError("not one flat row per sample")
        except (ValueError, TypeError):  # one entry per field, or a sample of the wrong shape: one by one
            self._write_rows_each(ep, s, items, lo, hi)
            return
        keep = (t >= lo) & (t <= hi)
        bad = keep & ~np.isfinite(t)
        if bad.any():
            s.bad += int(np.count_nonzero(bad))
            keep &= ~bad
        rows = np.empty((n, 1 + w), dtype=np.float64)
        rows[:, 0] = t
        rows[:, 1:] = vals.reshape(n, w)
        if not keep.all():
            rows = rows[keep]
        if rows.shape[0]:
            ep.staging.add_rows(s.name, rows)

    def _write_rows_each(self, ep: _Episode, s: Stream, items: list, lo: float, hi: float) -> None:
        w = s.schema.width
        rows = np.empty((len(items), 1 + w), dtype=np.float64)
        k = 0
        for t, v in items:
            if not lo <= t <= hi:
                continue
            try:
                row = np.asarray(v, dtype=np.float64).reshape(-1)
            except (ValueError, TypeError):  # one entry per field: flatten each
                try:
                    row = np.concatenate([np.ravel(np.asarray(x, dtype=np.float64)) for x in v])
                except (ValueError, TypeError):
                    row = None
            if row is None or row.shape[0] != w or not np.isfinite(t):
                s.bad += 1
                continue
            rows[k, 0] = t
            rows[k, 1:] = row
            k += 1
        if k:
            ep.staging.add_rows(s.name, rows[:k])

    def _write_frames(self, ep: _Episode, s: Stream, items: list, lo: float, hi: float) -> None:
        shape = s.schema.fields[0].shape
        written: list[float] = []  # index records of frames another process wrote: their times in one write
        for t, frame in items:
            if isinstance(frame, _Written):  # the writer process already wrote the chunk, inside the window
                if frame.i != ep.staging.counts[s.name] + len(written):
                    s.bad += 1
                    continue
                written.append(float(t))
                continue
            if written:
                ep.staging.add_written_frames(s.name, written)
                written = []
            if not lo <= t <= hi:
                continue
            a = np.asarray(frame)
            if a.shape != shape or a.dtype != np.uint8 or not np.isfinite(t):
                s.bad += 1
                continue
            ep.staging.add_frame(s.name, float(t), a)
        if written:
            ep.staging.add_written_frames(s.name, written)

    def _w_start(self, task: str, meta: dict) -> _Episode:
        # the anchor: the wall clock read between two monotonic reads, the tightest pair of a few
        best = None
        for _ in range(5):
            m0 = time.monotonic()
            u = time.time()
            m1 = time.monotonic()
            if best is None or m1 - m0 < best[2]:
                best = ((m0 + m1) / 2, u, m1 - m0)
        anchor = {"monotonic_s": best[0], "unix_s": best[1], "uncertainty_s": best[2]}
        streams = {n: s.schema for n, s in self._streams.items()}
        man = {
            "t_start_s": best[0],
            "wall_anchor": anchor,
            "task": task,
            "meta": meta,
            "table_rate_hz": self.config.table_rate_hz,
        }
        st = stg.StagingEpisode(
            self._writer.new_staging_dir(), streams, man, self.config.compressor, self.config.image_compressor
        )
        st.create()
        return _Episode(st, t_start_s=np.inf, task=task)  # the control thread sets the start

    def _w_discard(self, ep: _Episode | None) -> None:
        if ep is None:
            return
        ep.staging.close()
        stg.remove(ep.staging.path)

    def _w_save(self, ep: _Episode, success: bool | None, meta: dict) -> EpisodeReport:
        st = ep.staging
        st.close()
        counters = {}
        for n, s in self._streams.items():
            d0, sd0, b0 = ep.start_counts.get(n, (0, 0, 0))
            counters[n] = {
                "dropped": s.dropped - d0,
                "source_dropped": s.source_dropped - sd0,
                "bad": s.bad - b0,
                "out_of_order": st.out_of_order.get(n, 0),
            }
        # the manifest's start is when appends opened; the episode window is [t_start, t_end]
        man = stg.read_manifest(st.path)
        man.update(t_start_s=ep.t_start_s, meta={**man.get("meta", {}), **meta})
        stg.write_json_atomic(st.path / ".zattrs", {stg.MANIFEST_KEY: man})
        man, native = stg.finalize(st.path, counters, ep.t_end_s, False, self.config.compressor)
        return self._commit(st.path, man, native, success)

    def _commit(self, path: Path, man: dict, native: dict, success: bool | None) -> EpisodeReport:
        cfg = self.config
        t0, t1 = man["t_start_s"], man["t_end_s"]
        failure = (man.get("meta") or {}).get("failure")
        quality = assess(native, t0, t1, cfg.table_rate_hz, cfg.quality, success, failure=failure)
        if man.get("recovered"):
            quality["flags"].append(
                {"code": "recovered", "stream": None, "detail": "rebuilt after a crash; the end may be missing"}
            )
            quality["ok"] = False
        t_grid, cols, frames = build_table(native, t0, t1, cfg.table_rate_hz, cfg.aliases, cfg.table_dtype)
        anchor = man["wall_anchor"]
        table = {
            "t_s": t_grid,
            "timestamp": anchor["unix_s"] + (t_grid - anchor["monotonic_s"]),
            **cols,
        }
        images = {key: (f"{key}/{native[key].schema.fields[0].name}", idx) for key, idx in frames.items()}
        record = {
            "task": man["task"],
            "t_start_s": t0,
            "t_end_s": t1,
            "duration_s": t1 - t0,
            "wall_anchor": anchor,
            "unix_start_s": anchor["unix_s"] + (t0 - anchor["monotonic_s"]),
            "steps": int(t_grid.shape[0]),
            "table_t0_s": float(t_grid[0]) if t_grid.shape[0] else None,
            "table_rate_hz": cfg.table_rate_hz,
            "meta": man.get("meta", {}),
            "recovered": bool(man.get("recovered")),
            "quality": quality,
        }
        index = self._writer.commit(path, table, images, record, self._dataset_attrs(native))
        return EpisodeReport(index, man["task"], t1 - t0, int(t_grid.shape[0]), quality, record)

    def _dataset_attrs(self, native: dict) -> dict:
        from glovity.record.store import FORMAT

        return {
            "format": FORMAT,
            "layout": "diffusion_policy replay buffer (zarr format 2): data/<key> time first, meta/episode_ends",
            "table_rate_hz": self.config.table_rate_hz,
            "aliases": {k: list(v) for k, v in self.config.aliases.items()},
            "streams": {n: s.schema.as_dict() for n, s in native.items()},
        }

    def _recover(self, path: Path) -> EpisodeReport:
        man, native = stg.finalize(path, None, None, True, self.config.compressor)
        if not man.get("recovered"):
            man = dict(man, recovered=True)
        return self._commit(path, man, native, None)
