"""A ring of camera frames in shared memory: one producer process, any number of reader processes.

Layout of the segment (`multiprocessing.shared_memory`, all little-endian):

    header (64 bytes): magic b"GLVRING1", version u32, slots u32, height u32, width u32, channels u32,
                       pad u32, fps f64 (configured rate), newest i64 (frame number of the newest
                       complete frame, -1 before the first), achieved_fps f64 (the producer's measured
                       rate), producer_pid i64
    slot k (k = frame % slots): seq u64, frame u64, wall_s f64, time_s f64, then H*W*C uint8 pixels
                       (each slot starts on a 64-byte boundary)

A frame is written seqlock-style: the slot's `seq` is made odd, the header fields and pixels are
written, then `seq` is made even again and `newest` is published. A reader reads `seq`, refuses an
odd one (being written), copies, and reads `seq` again: a different value means the producer wrote
the slot during the copy (a torn frame), which is rejected, never returned. Readers never write.
On x86-64 (TSO) plain stores from numpy are seen by other processes in program order, which is all
the protocol needs; `wall_s` is the producer's time.monotonic() when the scene was taken (one clock
for every process on the machine).

Python 3.11's SharedMemory registers every attached segment with the resource tracker, which would
unlink the producer's segment when a reader exits; readers unregister it (`attach`).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory

import numpy as np

MAGIC = b"GLVRING1"
VERSION = 1
HEADER = struct.Struct("<8sIIIIII d q d q")  # 64 bytes
SLOT_HEADER = 32
_SLOT_DT = np.dtype([("seq", "<u8"), ("frame", "<u8"), ("wall_s", "<f8"), ("time_s", "<f8")])


class RingError(RuntimeError):
    """A ring that cannot be attached (missing, not a frame ring, other size)."""


class TornRead(RingError):  # noqa: N818 - a condition the reader retries, named for what happened
    """The producer wrote the slot while it was being read (or the frame was overwritten)."""


@dataclass(frozen=True)
class RingFrame:
    frame: int  # the producer's frame number (0, 1, 2, ...: gaps are frames this reader missed)
    wall_s: float  # time.monotonic() of the scene in the producer
    time_s: float  # simulated time of the scene (0 for a non-simulated producer)
    rgb: np.ndarray  # (H, W, C) uint8, the reader's own copy


def _slot_bytes(height: int, width: int, channels: int) -> int:
    n = SLOT_HEADER + height * width * channels
    return (n + 63) // 64 * 64


class FrameRing:
    """Create with `FrameRing.create(...)` (the producer) or `FrameRing.attach(name)` (a reader)."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self.shm = shm
        self.owner = owner
        self._tracked = owner  # registered with this process's resource tracker (the creator only)
        buf = shm.buf
        magic, version, slots, h, w, c, _pad, fps, _newest, _ach, _pid = HEADER.unpack_from(buf, 0)
        if magic != MAGIC or version != VERSION:
            raise RingError(f"shared memory {shm.name!r} is not a glovity frame ring (magic {magic!r})")
        self.slots, self.height, self.width, self.channels, self.fps = slots, h, w, c, fps
        self.slot_bytes = _slot_bytes(h, w, c)
        need = HEADER.size + slots * self.slot_bytes
        if shm.size < need:
            raise RingError(f"shared memory {shm.name!r} is {shm.size} bytes, a {slots}x{w}x{h} ring needs {need}")
        self._newest = np.ndarray((), "<i8", buf, 40)
        self._achieved = np.ndarray((), "<f8", buf, 48)
        self._hdr = []
        self._px = []
        for k in range(slots):
            off = HEADER.size + k * self.slot_bytes
            self._hdr.append(np.ndarray((), _SLOT_DT, buf, off))
            self._px.append(np.ndarray((h, w, c), np.uint8, buf, off + SLOT_HEADER))
        self._written = int(self._newest) + 1

    # -- producer ----------------------------------------------------------------------------
    @classmethod
    def create(
        cls, slots: int, height: int, width: int, fps: float, channels: int = 3, name: str | None = None
    ) -> FrameRing:
        if not 2 <= slots <= 4096 or height < 1 or width < 1 or channels < 1 or not fps > 0:
            raise RingError(f"ring: slots {slots} (2..4096), {width}x{height}x{channels}, fps {fps} (> 0)")
        size = HEADER.size + slots * _slot_bytes(height, width, channels)
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        HEADER.pack_into(
            shm.buf, 0, MAGIC, VERSION, slots, height, width, channels, 0, float(fps), -1, 0.0, os.getpid()
        )
        return cls(shm, owner=True)

    def write(self, rgb: np.ndarray, wall_s: float, time_s: float = 0.0) -> int:
        """Publish one frame (copied into the next slot); returns its frame number."""
        n = self._written
        k = n % self.slots
        h = self._hdr[k]
        s = int(h["seq"])
        h["seq"] = s + 1 if s % 2 == 0 else s + 2  # odd: being written
        h["frame"] = n
        h["wall_s"] = wall_s
        h["time_s"] = time_s
        self._px[k][...] = rgb
        h["seq"] = int(h["seq"]) + 1  # even again: complete
        self._newest[...] = n
        self._written = n + 1
        return n

    def set_achieved_fps(self, fps: float) -> None:
        self._achieved[...] = fps

    # -- readers -----------------------------------------------------------------------------
    @classmethod
    def attach(cls, name: str) -> FrameRing:
        try:
            shm = shared_memory.SharedMemory(name=name, create=False)
        except FileNotFoundError:
            raise RingError(
                f"camera ring {name!r}: no such shared memory; is the twin's camera renderer running "
                "(`glovity twin world --camera scene`)?"
            ) from None
        try:
            resource_tracker.unregister(shm._name, "shared_memory")  # a reader must not unlink it at exit
        except Exception:  # noqa: BLE001 - tracker details differ between Python versions
            pass
        try:
            return cls(shm, owner=False)
        except BaseException:
            shm.close()
            raise

    @property
    def newest(self) -> int:
        """Frame number of the newest complete frame (-1: none yet)."""
        return int(self._newest)

    @property
    def achieved_fps(self) -> float:
        return float(self._achieved)

    @property
    def producer_pid(self) -> int:
        return HEADER.unpack_from(self.shm.buf, 0)[10]

    def read(self, frame: int | None = None, out: np.ndarray | None = None) -> RingFrame:
        """Copy frame `frame` (default the newest); TornRead if it is being written, was overwritten
        or changed during the copy. `out` (H, W, C) uint8 receives the pixels (else a new array)."""
        n = self.newest if frame is None else frame
        if n < 0:
            raise TornRead("no frame yet")
        k = n % self.slots
        h = self._hdr[k]
        s1 = int(h["seq"])
        if s1 % 2:
            raise TornRead(f"frame {n}: slot {k} is being written")
        if int(h["frame"]) != n:
            raise TornRead(f"frame {n}: slot {k} holds frame {int(h['frame'])} (overwritten or not yet written)")
        wall_s, time_s = float(h["wall_s"]), float(h["time_s"])
        if out is None:
            out = np.empty((self.height, self.width, self.channels), np.uint8)
        self._copy(out, k)
        if int(h["seq"]) != s1:
            raise TornRead(f"frame {n}: slot {k} was written during the copy")
        return RingFrame(n, wall_s, time_s, out)

    def _copy(self, out: np.ndarray, k: int) -> None:
        np.copyto(out, self._px[k])

    # -- both --------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.shm.name

    def info(self) -> dict:
        return {"shm": self.name, "slots": self.slots, "width": self.width, "height": self.height, "fps": self.fps}

    def close(self) -> None:
        """Detach; the producer also unlinks the segment (readers that are attached keep their mapping)."""
        self._hdr.clear()
        self._px.clear()
        self._newest = self._achieved = None
        try:
            self.shm.close()
        except BufferError:  # a caller still holds a view: the mapping goes with the process
            pass
        if self.owner:
            if not self._tracked:  # an attached ring made owner (a producer that died): balance the tracker
                try:
                    resource_tracker.register(self.shm._name, "shared_memory")
                except Exception:  # noqa: BLE001
                    pass
            try:
                self.shm.unlink()
            except FileNotFoundError:
                if not self._tracked:
                    try:
                        resource_tracker.unregister(self.shm._name, "shared_memory")
                    except Exception:  # noqa: BLE001
                        pass

    def __enter__(self) -> FrameRing:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
