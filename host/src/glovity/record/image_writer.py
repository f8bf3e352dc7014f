"""The image path's own process: a camera source -> the episode's staging chunk files.

Why: encoding and writing 640x480 RGB at 30 fps (27.6 MB/s) from the control paths' process added
about 1.4 ms to their p99 latency (tests/bench/bench_record.py). Here the frames never enter that
process: this child opens the camera itself (the twin's shared-memory ring, an OpenCV device or a
RealSense, from a small JSON spec), writes each frame of an episode as one zarr chunk file into the
episode's staging directory (the same files `StagingEpisode.add_frame` writes: `<i>.0.0.0`, written
to a temporary name and renamed), and reports a small index record per frame to the recorder, which
appends the frame's time to the staging's `raw.f64` after the chunk exists (frame first, then its
time: a crash leaves a chunk without a time, which `finalize` ignores, never a time without a chunk).

    python -m glovity.record.image_writer '{"camera": {"kind": "twin", "shm": ..., ...}, "compressor": "none"}'

stdin (JSON lines): {"start": DIR, "t0": T} writes frames stamped >= T as chunks 0, 1, ... into DIR;
{"stop": T_END, "wait_s": S} writes the frames stamped <= T_END still coming (a frame is stamped when
its scene was taken, and arrives a render later) until one stamped after T_END arrives or no frame
has come for S seconds (a stalled source), then replies; {"quit": true}. End of stdin (the recorder is gone, even by SIGKILL) ends it too.
stdout (JSON lines): {"ready": {"width", "height", "fps"}} once; {"i": i, "t": t_s, "seq": seq} per
frame written (sent in batches, every INDEX_BATCH_S, and before any other message); {"dropped": n} for frames the source numbered but this process never got, while
recording; {"stopped": n_written}; {"error": "..."} (then exit 1).

`ImageWriterProcess` is the recorder's handle on it.
"""

from __future__ import annotations

import collections
import ctypes
import json
import logging
import os
import queue
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable

import numpy as np

from glovity import priority
from glovity.errors import DeviceError

log = logging.getLogger(__name__)


_DIRECT = {"ok": hasattr(os, "O_DIRECT") and os.environ.get("GLOVITY_IMAGE_DIRECT", "1") != "0"}
_BLOCK = 4096
IMAGE_WRITER_NICE = int(os.environ.get("GLOVITY_IMAGE_WRITER_NICE", "10"))
INDEX_BATCH_S = 0.1  # index records are sent this often (a crash loses at most these frames' times)
BACKLOG = 3  # frames kept for a start command that arrives after frames stamped after its t0


def aligned_frame(height: int, width: int) -> np.ndarray:
    """A frame buffer on a page boundary (anonymous mmap): what O_DIRECT writes need."""
    import mmap

    return np.frombuffer(mmap.mmap(-1, height * width * 3), np.uint8).reshape(height, width, 3)


def _write_chunk(d: str, i: int, frame: np.ndarray, codec) -> None:
    tmp = f"{d}/.{i}.partial"
    data = frame.data if codec is None else codec.encode(frame)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    # O_DIRECT: the frame goes from this buffer to the disk in this process's own context, not through
    # dirty pages the kernel's flusher threads write back later on whatever CPU (measured: that writeback
    # on the control paths' CPU is what still cost them p99); raw page-aligned frames of whole blocks only
    direct = _DIRECT["ok"] and codec is None and len(data) % _BLOCK == 0 and frame.ctypes.data % _BLOCK == 0
    try:
        fd = os.open(tmp, flags | (os.O_DIRECT if direct else 0), 0o644)
    except OSError:  # a filesystem without O_DIRECT (tmpfs): the ordinary way from now on
        _DIRECT["ok"] = direct = False
        fd = os.open(tmp, flags, 0o644)
    try:
        view = memoryview(data).cast("B")
        try:
            while view:
                view = view[os.write(fd, view) :]
        except OSError:
            if not direct:
                raise
            _DIRECT["ok"] = False  # refused on this filesystem: write it the ordinary way
            os.close(fd)
            fd = os.open(tmp, flags, 0o644)
            view = memoryview(data).cast("B")
            while view:
                view = view[os.write(fd, view) :]
    finally:
        os.close(fd)
    os.replace(tmp, f"{d}/{i}.0.0.0")


def _child(spec: dict) -> int:
    from glovity.record.cameras import CameraError, TwinCamera, camera_from_spec
    from glovity.record.store import compressor

    out = sys.stdout

    # Index records go out in batches (one write every INDEX_BATCH_S): each write wakes the recorder's reader
    # thread, which then takes the GIL from the control threads; 30 wakes a second became 10. Any other
    # message sends the batch first, so the order is kept and every record precedes "stopped".
    pending: list[str] = []
    first = [0.0]

    def send() -> None:
        if pending:
            out.write("".join(pending))
            out.flush()
            pending.clear()

    def say(msg: dict) -> None:
        pending.append(json.dumps(msg) + "\n")
        if "i" not in msg:
            send()
        elif len(pending) == 1:
            first[0] = time.monotonic()

    def send_due() -> None:
        if pending and time.monotonic() - first[0] >= INDEX_BATCH_S:
            send()

    # Below the control paths' threads: a frame waits in the ring (a second) or the backlog, a control
    # command cannot; the scheduler lets them preempt this process when they wake
    # (a realtime rig's SCHED_RR is inherited by this process, and nice means nothing to a real-time task)
    priority.background(int(spec.get("nice", IMAGE_WRITER_NICE)), "image writer")
    policy = os.environ.get("GLOVITY_IMAGE_WRITER_POLICY", "normal")
    if policy in ("idle", "batch") and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE if policy == "idle" else os.SCHED_BATCH, os.sched_param(0))
        except OSError as exc:  # an experiment's knob: say that it did not take, and run as normal
            log.warning("image writer: GLOVITY_IMAGE_WRITER_POLICY=%s refused (%s); running as normal", policy, exc)
    cam = camera_from_spec(spec["camera"])
    codec = compressor(spec.get("compressor", "none"))
    try:
        cam.connect()
    except Exception as exc:  # noqa: BLE001 - the recorder shows the camera's own message
        say({"error": str(exc)})
        return 1
    cmds: queue.Queue = queue.Queue()

    def read_stdin() -> None:
        for line in sys.stdin:
            try:
                cmds.put(json.loads(line))
            except ValueError:
                continue
        cmds.put({"quit": True})

    threading.Thread(target=read_stdin, daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *_: cmds.put({"quit": True}))
    say({"ready": {"width": cam.width, "height": cam.height, "fps": cam.fps}})
    # A few frames read before a start command arrives may be stamped after its t0: they are kept (in
    # rotating buffers, no copies) and written when it arrives, so the episode starts with its first frame.
    backlog: collections.deque = collections.deque(maxlen=BACKLOG)
    bufs = [aligned_frame(cam.height, cam.width) for _ in range(BACKLOG + 1)]
    twin = isinstance(cam, TwinCamera)
    st = {"dir": None, "t0": 0.0, "t_end": None, "deadline": 0.0, "wait_s": 0.5, "i": 0}

    def handle(f, gap: int) -> None:
        if st["dir"] is None or f.t_s < st["t0"]:
            return
        if gap > 0:
            say({"dropped": gap})
        if st["t_end"] is not None and f.t_s > st["t_end"]:
            say({"stopped": st["i"]})
            st["dir"] = None
            return
        _write_chunk(st["dir"], st["i"], np.ascontiguousarray(f.rgb), codec)
        say({"i": st["i"], "t": f.t_s, "seq": f.seq})
        st["i"] += 1
        send_due()

    last_seq = None
    k = 0
    try:
        while True:
            try:
                while True:
                    c = cmds.get_nowait()
                    if "quit" in c:
                        return 0
                    if "start" in c:
                        st.update(dir=c["start"], t0=float(c["t0"]), t_end=None, i=0)
                        for f, gap in backlog:
                            handle(f, gap)
                    elif "stop" in c:
                        if st["dir"] is None:
                            say({"stopped": 0})
                        else:
                            st.update(t_end=float(c["stop"]), wait_s=float(c.get("wait_s", 0.5)))
                            st["deadline"] = time.monotonic() + st["wait_s"]
            except queue.Empty:
                pass
            send_due()
            if st["dir"] is not None and st["t_end"] is not None and time.monotonic() > st["deadline"]:
                say({"stopped": st["i"]})
                st["dir"] = None
            try:
                if twin:
                    f = cam.read(timeout_s=0.1, out=bufs[k % len(bufs)])
                    k += 1
                else:
                    f = cam.read(timeout_s=1.0)
            except CameraError as exc:
                if twin and "no frame" in str(exc):
                    continue  # a stalled renderer: the recording's stale and cadence gates show it
                say({"error": str(exc)})
                return 1
            gap = 0 if last_seq is None else f.seq - last_seq - 1
            last_seq = f.seq
            if st["t_end"] is not None:
                st["deadline"] = time.monotonic() + st["wait_s"]  # frames still coming: the source is not stalled
            backlog.append((f, gap))
            handle(f, gap)
    finally:
        try:
            send()
        except (OSError, ValueError):  # the recorder is gone
            pass
        cam.close()


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class ImageWriterProcess:
    """The recorder's handle on one image writer process (one camera stream)."""

    def __init__(
        self,
        name: str,
        camera_spec: dict,
        compressor: str = "none",
        on_frame: Callable[[int, float, int], None] | None = None,
        on_dropped: Callable[[int], None] | None = None,
    ) -> None:
        self.name = name
        self.spec = {"camera": dict(camera_spec), "compressor": compressor}
        self.on_frame, self.on_dropped = on_frame, on_dropped
        self.proc: subprocess.Popen | None = None
        self.info: dict = {}
        self.error: str | None = None
        self.frames = 0  # written, over the process's life
        self._stopped = threading.Event()
        self._stopped_n = 0
        self._err = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def fps(self) -> float:
        return float(self.info.get("fps") or self.spec["camera"].get("fps", 30.0))

    def start(self, timeout_s: float = 60.0) -> dict:
        self._err = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "glovity.record.image_writer", json.dumps(self.spec)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=_die_with_parent,
        )
        deadline = time.monotonic() + timeout_s
        line = ""
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                break
            if self.proc.poll() is not None:
                break
        msg = json.loads(line) if line.strip().startswith("{") else {}
        if "ready" not in msg:
            self.close()
            why = msg.get("error") or self._stderr_tail() or f"no start-up line within {timeout_s:g} s"
            raise DeviceError(f"camera {self.name}: the image writer process did not start: {why}")
        self.info = msg["ready"]
        self._reader = threading.Thread(target=self._read, name=f"image-writer-{self.name}", daemon=True)
        self._reader.start()
        return self.info

    def _stderr_tail(self) -> str:
        try:
            self._err.seek(0)
            return self._err.read().decode("utf-8", "replace").strip()[-600:]
        except (OSError, ValueError, AttributeError):
            return ""

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if "i" in msg:
                self.frames += 1
                if self.on_frame is not None:
                    self.on_frame(int(msg["i"]), float(msg["t"]), int(msg["seq"]))
            elif "dropped" in msg:
                if self.on_dropped is not None:
                    self.on_dropped(int(msg["dropped"]))
            elif "stopped" in msg:
                self._stopped_n = int(msg["stopped"])
                self._stopped.set()
            elif "error" in msg:
                self.error = str(msg["error"])
                log.error("camera %s: %s", self.name, self.error)
        if self.error is None and not self._closing:
            self.error = f"the image writer process exited ({self._stderr_tail() or 'no message'})"
        self._stopped.set()

    _closing = False

    def _send(self, msg: dict) -> None:
        if self.proc is None or self.proc.poll() is not None:
            raise DeviceError(f"camera {self.name}: the image writer process is gone ({self.error or 'exited'})")
        with self._lock:
            self.proc.stdin.write(json.dumps(msg) + "\n")
            self.proc.stdin.flush()

    def begin(self, directory: str, t0_s: float) -> None:
        """Write the frames stamped from t0_s on as chunks 0, 1, ... into `directory`."""
        self._stopped.clear()
        self._send({"start": str(directory), "t0": t0_s})

    def end(self, t_end_s: float, wait_s: float | None = None, timeout_s: float = 10.0) -> int:
        """Stop at t_end_s (frames stamped before it that are still being rendered are waited for, up to
        wait_s); returns when every index record of the episode has been delivered to on_frame."""
        if wait_s is None:
            wait_s = max(0.3, 3.0 / self.fps)
        try:
            self._send({"stop": t_end_s, "wait_s": wait_s})
        except (DeviceError, OSError, ValueError) as exc:
            # the episode is still saved: its camera stream ends where the process died (stale gate)
            log.error("camera %s: %s", self.name, exc)
            return self._stopped_n
        if not self._stopped.wait(timeout_s + wait_s):
            log.error("camera %s: the image writer process did not stop within %g s", self.name, timeout_s)
        return self._stopped_n

    def close(self) -> None:
        self._closing = True
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            try:
                self._send({"quit": True})
                p.stdin.close()
            except (OSError, DeviceError, ValueError):
                pass
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        if self._reader is not None:
            self._reader.join(2.0)
        for f in (p.stdin, p.stdout):
            try:
                f.close()
            except (OSError, ValueError):
                pass
        if self._err is not None:
            self._err.close()
        self.proc = None


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    raise SystemExit(_child(json.loads(sys.argv[1])))
