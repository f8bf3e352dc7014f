"""One episode on its way to disk: append-only files while recording, native zarr arrays at the end.

While an episode is recorded the writer thread appends to DIR/.staging/<id>/, which is
already laid out as the episode's native zarr group:

    .zgroup, .zattrs            {"glovity_episode": manifest: start time, wall-clock anchor, task, ...}
    <stream>/.zgroup, .zattrs   {"schema": ..., "counters": ...}
    <stream>/raw.f64            low-dim: rows of float64 [t_s, values...]; image: one t_s per frame
    <stream>/rgb/               image frames, one chunk per frame, in a zarr array whose shape is a
                                capacity (doubled when full; cut to the frame count at the end)

Every append is a plain write (a torn last row after SIGKILL is cut off), so a crashed
episode can still be read back; `finalize` turns the raw files into `<stream>/t_s` and
`<stream>/<field>` arrays and marks the manifest final (the last write).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from glovity.record.resample import NativeStream
from glovity.record.schema import StreamSchema
from glovity.record.store import _zarr, compressor, lowdim_chunk_rows, write_json_atomic

log = logging.getLogger(__name__)

RAW = "raw.f64"
IMAGE_CAPACITY = 1024  # frames before the staging image array is first enlarged (34 s at 30 fps)
MANIFEST_KEY = "glovity_episode"


def _write_group(path: Path, attrs: dict) -> None:
    path.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path / ".zgroup", {"zarr_format": 2})
    write_json_atomic(path / ".zattrs", attrs)


def read_manifest(path: Path) -> dict:
    return json.loads((path / ".zattrs").read_text())[MANIFEST_KEY]


class StagingEpisode:
    """Writer-thread side of the episode being recorded (not thread-safe: one writer thread)."""

    def __init__(
        self,
        path: Path,
        streams: dict[str, StreamSchema],
        manifest: dict,
        compressor_kind: str = "default",
        image_compressor_kind: str = "default",
    ):
        self.path = path
        self.streams = streams
        self.manifest = dict(manifest, final=False)
        self.compressor_kind = compressor_kind
        self._files: dict[str, object] = {}
        self._images: dict[str, object] = {}
        self._codec = compressor(image_compressor_kind)
        self._chunk_tail: dict[str, str] = {}
        self.last_t: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.out_of_order: dict[str, int] = {}

    def create(self) -> None:
        zarr = _zarr()
        _write_group(self.path, {MANIFEST_KEY: self.manifest})
        for name, sch in self.streams.items():
            _write_group(self.path / name, {"schema": sch.as_dict(), "counters": {}})
            self._files[name] = open(self.path / name / RAW, "ab", buffering=0)  # noqa: SIM115 (closed in close())
            self.counts[name] = 0
            self.out_of_order[name] = 0
            if sch.kind == "image":
                f = sch.fields[0]
                self._images[name] = zarr.open_array(
                    str(self.path / name / f.name),
                    mode="w",
                    shape=(IMAGE_CAPACITY, *f.shape),
                    chunks=(1, *f.shape),
                    dtype=f.dtype,
                    compressor=self._codec,
                    order="C",
                    filters=None,
                )
                self._chunk_tail[name] = ".".join("0" * len(f.shape))

    def _note_time(self, name: str, t: np.ndarray) -> None:
        last = self.last_t.get(name, -np.inf)
        back = int(np.count_nonzero(t[1:] < t[:-1])) if t.shape[0] > 1 else 0
        self.out_of_order[name] += back + int(t[0] < last)
        self.last_t[name] = max(last, float(t.max()))
        self.counts[name] += int(t.shape[0])

    def _write(self, name: str, data: bytes) -> None:
        # unbuffered: one write(2) per call, without the GIL; in the OS at once (survives a SIGKILL)
        f = self._files[name]
        view = memoryview(data)
        while view:
            view = view[f.write(view) :]

    def add_rows(self, name: str, rows: np.ndarray) -> None:
        """rows: (n, 1 + width) float64, time first."""
        self._note_time(name, rows[:, 0])
        self._write(name, np.ascontiguousarray(rows, dtype="<f8").tobytes())

    def add_frame(self, name: str, t_s: float, frame: np.ndarray) -> None:
        arr = self._images[name]
        i = self.counts[name]
        if i >= arr.shape[0]:
            arr.resize(2 * arr.shape[0], *arr.shape[1:])  # rewriting the shape per frame would cost more
        # The chunk file written directly: a zarr format-2 chunk with no filters is the compressor's
        # encoding of the C-ordered frame. Compression and the file calls run without the GIL,
        # so this thread barely holds it while the device threads need it.
        d = self.path / name / self.streams[name].fields[0].name
        tmp = f"{d}/.{i}.partial"
        frame = np.ascontiguousarray(frame)
        data = frame.data if self._codec is None else self._codec.encode(frame)
        # os.open/os.write rather than open(): measured, the io objects' set-up held the GIL long
        # enough to add milliseconds to a control thread's p99; os.write releases it
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data).cast("B")
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
        os.replace(tmp, f"{d}/{i}.{self._chunk_tail[name]}")  # the frame first, then its time
        self._note_time(name, np.array([t_s]))
        self._write(name, np.float64(t_s).astype("<f8").tobytes())

    def frame_dir(self, name: str) -> Path:
        """The image stream's chunk directory (an image writer process writes `<i>.0.0.0` files into it)."""
        return self.path / name / self.streams[name].fields[0].name

    def add_written_frames(self, name: str, t_s: list[float]) -> None:
        """Frames counts[name], counts[name] + 1, ..., whose chunk files another process wrote: record their times."""
        arr = self._images[name]
        while self.counts[name] + len(t_s) > arr.shape[0]:
            arr.resize(2 * arr.shape[0], *arr.shape[1:])
        t = np.array(t_s, dtype="<f8")
        self._note_time(name, t)
        self._write(name, t.tobytes())

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()


def _read_raw(path: Path, width: int) -> np.ndarray:
    if not path.exists():
        return np.zeros((0, 1 + width))
    raw = np.fromfile(path, dtype="<f8")
    n = raw.size // (1 + width)
    if raw.size != n * (1 + width):
        log.warning("%s: cutting off a torn last record (%d values)", path, raw.size - n * (1 + width))
    return raw[: n * (1 + width)].reshape(n, 1 + width)


def _write_array(group_path: Path, name: str, values: np.ndarray, kind: str) -> None:
    zarr = _zarr()
    per = int(np.prod(values.shape[1:], dtype=np.int64)) * values.dtype.itemsize
    rows = lowdim_chunk_rows(per) if values.shape[0] else 1
    zarr.open_array(
        str(group_path / name),
        mode="w",
        shape=values.shape,
        chunks=(max(1, min(rows, values.shape[0] or 1)), *values.shape[1:]),
        dtype=values.dtype,
        compressor=compressor(kind),
    )[...] = values


def finalize(
    path: Path,
    counters: dict[str, dict[str, int]] | None = None,
    t_end_s: float | None = None,
    recovered: bool = False,
    compressor_kind: str = "default",
) -> tuple[dict, dict[str, NativeStream]]:
    """Raw files -> native arrays (idempotent on a final episode); returns (manifest, streams)."""
    zarr = _zarr()
    man = read_manifest(path)
    if man.get("final"):
        return man, load_native(path)
    streams: dict[str, NativeStream] = {}
    last_t = man["t_start_s"]
    for sdir in sorted(p for p in path.iterdir() if p.is_dir()):
        attrs = json.loads((sdir / ".zattrs").read_text())
        sch = StreamSchema.from_dict(attrs["schema"])
        c = dict((counters or {}).get(sdir.name, {}))
        if sch.kind == "image":
            f = sch.fields[0]
            t = np.fromfile(sdir / RAW, dtype="<f8") if (sdir / RAW).exists() else np.zeros(0)
            if t_end_s is not None:
                t = t[: int(np.searchsorted(t, t_end_s, side="right"))]  # frames come in order
            arr = zarr.open_array(str(sdir / f.name), mode="r+")
            n = min(arr.shape[0], t.shape[0])
            while n and not (sdir / f.name / f"{n - 1}.0.0.0").exists():
                n -= 1  # a frame whose chunk never reached the disk
            if arr.shape[0] != n:
                arr.resize(n, *arr.shape[1:])
            t = t[:n]
            values = {f.name: arr}
        else:
            rows = _read_raw(sdir / RAW, sch.width)
            if t_end_s is not None:
                rows = rows[rows[:, 0] <= t_end_s]  # stamped after the end, but queued before it was seen
            if rows.shape[0] and np.any(np.diff(rows[:, 0]) < 0):
                c.setdefault("out_of_order", int(np.count_nonzero(np.diff(rows[:, 0]) < 0)))
                rows = rows[np.argsort(rows[:, 0], kind="stable")]
            t = rows[:, 0].copy()
            values, col = {}, 1
            for f in sch.fields:
                v = rows[:, col : col + f.size].reshape(rows.shape[0], *f.shape)
                col += f.size
                values[f.name] = (v != 0) if f.dtype == "bool" else v.astype(f.dtype)
                _write_array(sdir, f.name, values[f.name], compressor_kind)
        _write_array(sdir, "t_s", t.astype(np.float64), compressor_kind)
        if t.shape[0]:
            last_t = max(last_t, float(t[-1]))
        write_json_atomic(sdir / ".zattrs", {"schema": sch.as_dict(), "counters": c})
        (sdir / RAW).unlink(missing_ok=True)
        streams[sdir.name] = NativeStream(sch, t, values, c)
    man = dict(man, final=True, recovered=recovered, t_end_s=t_end_s if t_end_s is not None else last_t)
    write_json_atomic(path / ".zattrs", {MANIFEST_KEY: man})  # last: marks the episode final
    return man, streams


def load_native(path: Path) -> dict[str, NativeStream]:
    """The native streams of a final episode group (images stay lazy zarr arrays)."""
    zarr = _zarr()
    out = {}
    for sdir in sorted(p for p in path.iterdir() if p.is_dir()):
        attrs = json.loads((sdir / ".zattrs").read_text())
        sch = StreamSchema.from_dict(attrs["schema"])
        t = zarr.open_array(str(sdir / "t_s"), mode="r")[:]
        values = {}
        for f in sch.fields:
            a = zarr.open_array(str(sdir / f.name), mode="r")
            values[f.name] = a if sch.kind == "image" else a[:]
        out[sdir.name] = NativeStream(sch, t, values, dict(attrs.get("counters", {})))
    return out


def describe(path: Path) -> str:
    """One line about a staging dir, for the log when it is discarded."""
    try:
        man = read_manifest(path)
    except (OSError, ValueError, KeyError):
        return f"{path.name} (no manifest)"
    sizes = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return f"{path.name} (task {man.get('task')!r}, started {man.get('wall_anchor', {}).get('unix_s')}, {sizes} bytes)"


def remove(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)
    if path.exists():  # pragma: no cover - permissions
        os.rename(path, path.with_name(path.name + ".trash"))
