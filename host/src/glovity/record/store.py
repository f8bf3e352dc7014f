"""The dataset on disk: a diffusion_policy replay buffer in zarr format 2, committed atomically.

Layout of a dataset directory DIR::

    DIR/replay.zarr/            zarr format-2 group (open it with diffusion_policy's ReplayBuffer)
        data/<key>              the fixed-rate table, time first, all of length episode_ends[-1]
        meta/episode_ends       int64, cumulative end index of each episode (no compressor)
        meta/.zattrs            {"episodes": [one record per episode: times, task, quality, ...]}
        native/episode_NNNNNN/  every stream at its native rate: <stream>/t_s, <stream>/<field>
        .zattrs                 {"glovity": dataset description: format, table rate, key table}
    DIR/.staging/<id>/          the episode being recorded (or one left by a crash): never listed
    DIR/.lock                   held by the one process that records into DIR

Commit protocol (an episode becomes visible only when complete). `meta/episode_ends` is
the list of episodes: the ReplayBuffer and our reader read exactly the first
episode_ends[-1] rows. To append an episode the writer

1. moves the finished native group into native/ (a rename; not listed yet);
2. writes the new rows of every data array while holding back the array's `.zarray`
   (so readers still see the old shape; a chunk file is replaced atomically by the
   DirectoryStore, and rows below the old shape are rewritten with the same bytes);
3. publishes each data array's new shape (one atomic file replace each), then the
   episode records (meta/.zattrs);
4. writes the new episode_ends chunk, then its `.zarray`: this single rename is the
   commit point.

A crash before 4 leaves episode_ends as it was: every earlier episode reads exactly as
before, and the data arrays may be longer than episode_ends[-1] (the ReplayBuffer slices
them, and `DatasetWriter.repair()` trims them on the next open). The first episode of a
new dataset is built in a scratch directory and renamed to replay.zarr in one step.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from glovity.errors import GlovityError

log = logging.getLogger(__name__)

STORE = "replay.zarr"
STAGING = ".staging"
FORMAT = 1
EPISODE_ENDS_CHUNK = 1024
_NEW_PREFIX = ".replay.zarr.new-"


class DatasetError(GlovityError):
    """The dataset directory is missing, locked, inconsistent or of another layout."""


def _zarr():
    from glovity.errors import require_package

    zarr = require_package("zarr", "record", "Recording demonstrations")
    if not zarr.__version__.startswith("2."):
        raise DatasetError(
            f"glovity writes zarr format 2 with zarr-python 2.18 (the diffusion_policy readers use zarr 2.x); "
            f"found zarr {zarr.__version__}. Fix: pip install 'zarr>=2.18.3,<3'"
        )
    return zarr


def compressor(kind: str = "default"):
    """The replay buffer's codecs: "default" Blosc lz4 5 without shuffle, "disk" Blosc zstd 5 bit-shuffle."""
    import numcodecs

    if kind == "default":
        return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    if kind == "disk":
        return numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.BITSHUFFLE)
    if kind == "none":
        return None
    raise DatasetError(f"compressor: must be 'default', 'disk' or 'none', got {kind!r}")


def lowdim_chunk_rows(per_row_bytes: int) -> int:
    """Time chunk of a low-dim array: about 256 kB (appends rewrite only the last chunk)."""
    return int(min(16384, max(512, (256 * 1024) // max(1, per_row_bytes))))


def episode_name(index: int) -> str:
    return f"episode_{index:06d}"


def write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_json_default))
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class _HeldMetadata:
    """A zarr store view that holds back `.zarray` writes until `publish()`.

    Chunks go straight to the directory; the new shape stays in memory, so readers
    keep seeing the old shape until it is published.
    """

    def __init__(self, base):
        from zarr.storage import Store

        class _Held(Store):
            def __init__(self, base_store, held):
                self._base = base_store
                self._held = held

            def __getitem__(self, key):
                if key in self._held:
                    return self._held[key]
                return self._base[key]

            def __setitem__(self, key, value):
                if key.endswith(".zarray"):
                    self._held[key] = value
                else:
                    self._base[key] = value

            def __delitem__(self, key):
                self._held.pop(key, None)
                del self._base[key]

            def __contains__(self, key):
                return key in self._held or key in self._base

            def __iter__(self):
                yield from self._held
                yield from (k for k in self._base if k not in self._held)

            def __len__(self):
                return len(set(self._held) | set(self._base))

            def listdir(self, path=""):
                return self._base.listdir(path)

        self.held: dict[str, bytes] = {}
        self.base = base
        self.store = _Held(base, self.held)

    def publish(self, key: str) -> None:
        self.base[key] = self.held.pop(key)


class DatasetWriter:
    """Creates, repairs and appends to one dataset directory (one writer at a time: DIR/.lock)."""

    def __init__(self, root: str | Path, compressor_kind: str = "default", image_compressor_kind: str = "default"):
        self.root = Path(root)
        self.compressor_kind = compressor_kind
        self.image_compressor_kind = image_compressor_kind
        self._lock_fd: int | None = None
        self.progress = None  # optional callable(done, total) while table frames are copied (long saves)

    # -- paths -------------------------------------------------------------------
    @property
    def store_path(self) -> Path:
        return self.root / STORE

    @property
    def staging_root(self) -> Path:
        return self.root / STAGING

    def new_staging_dir(self) -> Path:
        d = self.staging_root / uuid.uuid4().hex[:12]
        d.mkdir(parents=True)
        return d

    # -- lifecycle -----------------------------------------------------------------
    def open(self) -> None:
        import fcntl

        _zarr()
        compressor(self.compressor_kind)  # validates the name
        if self.root.exists() and not self.root.is_dir():
            raise DatasetError(f"{self.root} is a file; give a directory for the dataset")
        if self.root.is_dir() and any(self.root.iterdir()) and not (self.root / ".lock").exists():
            if not self.store_path.exists():
                raise DatasetError(
                    f"{self.root} exists and is not a glovity dataset (no {STORE}); give a new or empty directory"
                )
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatasetError(
                f"{self.root} is being recorded by another process (it holds {self.root / '.lock'}); "
                "stop that recording or choose another directory"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        self.staging_root.mkdir(exist_ok=True)

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    # -- reading the committed state ----------------------------------------------------
    def _dstore(self):
        return _zarr().DirectoryStore(str(self.store_path))

    def n_episodes(self) -> int:
        if not self.store_path.exists():
            return 0
        zarr = _zarr()
        return int(zarr.open_array(self._dstore(), path="meta/episode_ends", mode="r").shape[0])

    def table_keys(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """Committed data keys -> (per-step shape, dtype)."""
        if not self.store_path.exists():
            return {}
        zarr = _zarr()
        g = zarr.open_group(self._dstore(), path="data", mode="r")
        return {k: (tuple(a.shape[1:]), str(a.dtype)) for k, a in g.arrays()}

    # -- repair ----------------------------------------------------------------------
    def repair(self) -> list[Path]:
        """Undo what a crash left half done; return the staging dirs of unfinished episodes.

        Trims data arrays longer than episode_ends[-1] and episode records beyond the
        committed count, and moves native groups that were never committed back to
        staging, so the caller can recover or discard each one.
        """
        zarr = _zarr()
        for leftover in sorted(self.root.glob(_NEW_PREFIX + "*")):
            # a first episode that never got renamed into place: keep its native data
            for ep in sorted((leftover / "native").glob("episode_*")):
                self._to_staging(ep)
            shutil.rmtree(leftover, ignore_errors=True)
            log.warning("removed an unfinished new dataset store %s (crash during the first save)", leftover)
        if self.store_path.exists():
            ds = self._dstore()
            ends = zarr.open_array(ds, path="meta/episode_ends", mode="r")[:]
            n = int(ends.shape[0])
            end = int(ends[-1]) if n else 0
            data = zarr.open_group(ds, path="data", mode="a")
            for key, arr in list(data.arrays()):
                if arr.shape[0] > end:
                    log.warning("dataset %s: trimming data/%s from %d to %d rows", self.root, key, arr.shape[0], end)
                    arr.resize(end, *arr.shape[1:])
            meta = zarr.open_group(ds, path="meta", mode="a")
            records = list(meta.attrs.get("episodes", []))
            if len(records) > n:
                meta.attrs["episodes"] = records[:n]
            native = self.store_path / "native"
            for ep in sorted(native.glob("episode_*")) if native.exists() else []:
                try:
                    idx = int(ep.name.split("_")[1])
                except (IndexError, ValueError):
                    continue
                if idx >= n:
                    self._to_staging(ep)
        return sorted(p for p in self.staging_root.iterdir() if p.is_dir()) if self.staging_root.exists() else []

    def _to_staging(self, native_dir: Path) -> None:
        self.staging_root.mkdir(exist_ok=True)
        dest = self.staging_root / f"orphan-{uuid.uuid4().hex[:8]}"
        os.rename(native_dir, dest)
        log.warning("moved uncommitted native episode %s back to %s", native_dir, dest)

    # -- commit ----------------------------------------------------------------------
    def check_table(self, keys: dict[str, tuple[tuple[int, ...], str]]) -> None:
        """Refuse an episode whose table columns differ from the dataset's (a replay buffer has one schema)."""
        have = self.table_keys()
        if not have:
            return
        if have != keys:
            missing = sorted(set(have) - set(keys))
            extra = sorted(set(keys) - set(have))
            changed = sorted(k for k in set(have) & set(keys) if have[k] != keys[k])
            parts = []
            if missing:
                parts.append(f"missing {', '.join(missing)}")
            if extra:
                parts.append(f"new {', '.join(extra)}")
            if changed:
                parts.append("changed " + ", ".join(f"{k} {have[k]} -> {keys[k]}" for k in changed))
            raise DatasetError(
                f"dataset {self.root} was recorded with other table columns ({'; '.join(parts)}); "
                "record the same streams, or into a new directory"
            )

    def commit(
        self,
        native_dir: Path,
        table: dict[str, np.ndarray],
        images: dict[str, tuple[str, np.ndarray]],
        record: dict,
        dataset_attrs: dict,
    ) -> int:
        """Append one episode; returns its index. `images`: key -> ("stream/field" of the native frames, indices)."""
        zarr = _zarr()
        steps = {v.shape[0] for v in table.values()} | {idx.shape[0] for _, idx in images.values()}
        if len(steps) != 1:
            raise DatasetError(f"table columns of different lengths: {sorted(steps)}")
        t_rows = steps.pop()
        keys = {k: (tuple(v.shape[1:]), str(v.dtype)) for k, v in table.items()}
        for key, (frames, _) in images.items():
            src = zarr.open_array(str(native_dir / frames), mode="r")
            keys[key] = (tuple(src.shape[1:]), str(src.dtype))
        self.check_table(keys)
        if not self.store_path.exists():
            return self._commit_first(native_dir, table, images, record, dataset_attrs, t_rows)
        ds = self._dstore()
        ends_arr = zarr.open_array(ds, path="meta/episode_ends", mode="r")
        n = int(ends_arr.shape[0])
        start = int(ends_arr[-1]) if n else 0
        native_group = self.store_path / "native"
        native_group.mkdir(exist_ok=True)
        dest = native_group / episode_name(n)
        if dest.exists():
            raise DatasetError(f"{dest} exists but is not committed; reopen the dataset to repair it")
        os.rename(native_dir, dest)  # 1. native data in place, not listed yet
        held = _HeldMetadata(ds)
        for key, v in table.items():  # 2. rows behind the old shape
            arr = zarr.open_array(held.store, path=f"data/{key}", mode="r+")
            arr.resize(start + t_rows, *arr.shape[1:])
            arr[start:] = v
        for key, (frames, idx) in images.items():
            arr = zarr.open_array(held.store, path=f"data/{key}", mode="r+")
            arr.resize(start + t_rows, *arr.shape[1:])
            self._copy_frames(ds, dest / frames, f"native/{dest.name}/{frames}", arr, f"data/{key}", start, idx)
        for key in [*table, *images]:  # 3. publish shapes, then the records
            held.publish(f"data/{key}/.zarray")
        meta = zarr.open_group(ds, path="meta", mode="a")
        meta.attrs["episodes"] = [*list(meta.attrs.get("episodes", []))[:n], record]
        ends = zarr.open_array(held.store, path="meta/episode_ends", mode="r+")
        ends.resize(n + 1)
        ends[n] = start + t_rows
        held.publish("meta/episode_ends/.zarray")  # 4. commit point
        zarr.open_group(ds, mode="a").attrs["glovity"] = dataset_attrs
        return n

    def _commit_first(self, native_dir, table, images, record, dataset_attrs, t_rows) -> int:
        zarr = _zarr()
        scratch = self.root / f"{_NEW_PREFIX}{uuid.uuid4().hex[:8]}"
        ds = zarr.DirectoryStore(str(scratch))
        root = zarr.group(store=ds)
        root.attrs["glovity"] = dataset_attrs
        data = root.create_group("data")
        meta = root.create_group("meta")
        root.create_group("native")
        dest = scratch / "native" / episode_name(0)
        os.rename(native_dir, dest)
        comp = compressor(self.compressor_kind)
        for key, v in table.items():
            rows = lowdim_chunk_rows(int(np.prod(v.shape[1:], dtype=np.int64)) * v.dtype.itemsize)
            data.array(key, v, chunks=(rows, *v.shape[1:]), compressor=comp)
        for key, (frames, idx) in images.items():
            src = zarr.open_array(str(dest / frames), mode="r")
            arr = data.zeros(
                key,
                shape=(t_rows, *src.shape[1:]),
                chunks=(1, *src.shape[1:]),
                dtype=src.dtype,
                compressor=compressor(self.image_compressor_kind),
            )
            self._copy_frames(ds, dest / frames, f"native/{dest.name}/{frames}", arr, f"data/{key}", 0, idx)
        meta.array("episode_ends", np.array([t_rows], dtype=np.int64), chunks=(EPISODE_ENDS_CHUNK,), compressor=None)
        meta.attrs["episodes"] = [record]
        os.rename(scratch, self.store_path)  # the whole store appears at once
        return 0

    def _copy_frames(self, ds, src_dir: Path, src_path: str, dst, dst_path: str, start: int, idx: np.ndarray) -> None:
        """Frames idx of the native image array into rows start.. of dst (one frame per chunk).

        When both arrays have the same codec, dtype and chunk shape, the encoded chunk bytes
        are copied as they are (a zarr format-2 chunk depends on nothing else).
        """
        import zarr

        src = zarr.open_array(str(src_dir), mode="r")
        same = (
            src.chunks == dst.chunks
            and src.chunks[0] == 1
            and src.dtype == dst.dtype
            and src.compressor == dst.compressor
            and not src.filters
            and not dst.filters
            and src.order == dst.order
        )
        tail = ".".join("0" * (len(src.shape) - 1))
        for k, j in enumerate(idx.tolist()):
            if self.progress is not None and k % 25 == 0:
                self.progress(k, len(idx))
            if j < 0:
                dst[start + k] = 0  # stream never delivered a frame (flagged stale)
                continue
            if same:
                key = f"{src_path}/{j}.{tail}"
                try:
                    ds[f"{dst_path}/{start + k}.{tail}"] = ds[key]
                    continue
                except KeyError:
                    pass
            dst[start + k] = src[j]


# -- reading ------------------------------------------------------------------------------


class Dataset:
    """Read-only view of a dataset directory (or its replay.zarr): committed episodes only."""

    def __init__(self, path: str | Path):
        p = Path(path)
        if p.name != STORE and (p / STORE).exists():
            p = p / STORE
        if not (p / ".zgroup").exists():
            hint = " (no episode saved yet?)" if (p.parent / STAGING).exists() or (p / STAGING).exists() else ""
            raise DatasetError(f"{path} is not a glovity dataset: no {STORE} found{hint}")
        zarr = _zarr()
        self.path = p
        self.root_dir = p.parent
        self._store = zarr.DirectoryStore(str(p))
        self.root = zarr.open_group(self._store, mode="r")
        self.episode_ends = np.asarray(self.root["meta/episode_ends"][:], dtype=np.int64)
        n = self.n_episodes
        self.episodes: list[dict] = list(self.root["meta"].attrs.get("episodes", []))[:n]
        self.attrs: dict = dict(self.root.attrs.get("glovity", {}))

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    def keys(self) -> list[str]:
        return sorted(self.root["data"].array_keys())

    def span(self, episode: int) -> tuple[int, int]:
        if not 0 <= episode < self.n_episodes:
            raise DatasetError(f"episode {episode} does not exist (the dataset has {self.n_episodes}: 0..)")
        start = int(self.episode_ends[episode - 1]) if episode else 0
        return start, int(self.episode_ends[episode])

    def table(self, episode: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        a, b = self.span(episode)
        return {k: self.root["data"][k][a:b] for k in (keys or self.keys())}

    def native(self, episode: int) -> dict:
        """stream -> NativeStream (t_s and low-dim fields loaded; image frames stay lazy zarr arrays)."""
        from glovity.record.staging import load_native

        self.span(episode)
        return load_native(self.path / "native" / episode_name(episode))

    def uncommitted(self) -> dict:
        """What a crash left behind that is not (yet) part of the dataset: for `dataset info`."""
        tails = {k: int(a.shape[0]) - self.n_steps for k, a in self.root["data"].arrays() if a.shape[0] > self.n_steps}
        staging = self.root_dir / STAGING
        partial = sorted(p.name for p in staging.iterdir() if p.is_dir()) if staging.exists() else []
        native = self.path / "native"
        orphans = (
            sorted(p.name for p in native.glob("episode_*") if int(p.name.split("_")[1]) >= self.n_episodes)
            if native.exists()
            else []
        )
        return {"table_rows_beyond_episode_ends": tails, "partial_episodes": partial, "orphan_native": orphans}


def iter_staging(root: str | Path) -> Iterator[Path]:
    s = Path(root) / STAGING
    if s.exists():
        yield from sorted(p for p in s.iterdir() if p.is_dir())
