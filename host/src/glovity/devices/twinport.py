"""Twin harness: serve an emulated device on a pseudo-terminal.

A twin keeps the pty master; drivers open the slave path exactly as they open
a /dev/ttyUSB* or /dev/ttyACM* device, so the driver cannot tell the two apart.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import select
import signal
import sys
import termios
import threading
import time
import tty

log = logging.getLogger(__name__)


class PtyPort:
    """Both ends of one pseudo-terminal; the emulator side reads and writes the master."""

    def __init__(self) -> None:
        self._master: int | None = None
        self._slave: int | None = None
        self.path: str | None = None
        self.tx_dropped_bytes = 0

    def open(self) -> str:
        master, slave = os.openpty()
        # Raw mode: no echo, no line discipline, every byte passes as-is.
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        # Holding the slave open means the master never sees EIO when a
        # client closes and reopens the port (a device does not vanish
        # because the host closed it).
        self.path = os.ttyname(slave)
        return self.path

    @property
    def is_open(self) -> bool:
        return self._master is not None

    def fileno(self) -> int:
        if self._master is None:
            raise OSError(errno.EBADF, "twin port is closed")
        return self._master

    def read(self, timeout_s: float, max_bytes: int = 4096) -> bytes:
        """Bytes the client wrote, waiting at most `timeout_s`; b'' on timeout."""
        fd = self.fileno()
        r, _, _ = select.select([fd], [], [], max(0.0, timeout_s))
        if not r:
            return b""
        try:
            return os.read(fd, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> int:
        """Send to the client without blocking; bytes that do not fit are dropped and counted.

        A real USB device whose host does not read also loses data rather
        than stalling forever.
        """
        fd = self.fileno()
        sent = 0
        view = memoryview(data)
        while sent < len(data):
            try:
                n = os.write(fd, view[sent:])
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EAGAIN):
                    break
                raise
            sent += n
        self.tx_dropped_bytes += len(data) - sent
        return sent

    def discard_input(self) -> None:
        if self._master is not None:
            try:
                while os.read(self._master, 65536):
                    pass
            except (BlockingIOError, OSError):
                pass

    def close(self) -> None:
        # Mark closed before the fds go, so the twin thread that finds its fd closed under it
        # (unplug() from another thread) sees is_open False and does not take it for a crash.
        fds = (self._master, self._slave)
        self._master = self._slave = None
        for fd in fds:
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass


class Twin:
    """Base class of device twins served on a pty.

    Subclasses implement `on_rx(data, now_s)` for bytes from the client and,
    if they stream, `tick(now_s)` which is called every `tick_period_s`.
    Both run on the twin's own thread; use `self.send()` to reply.
    """

    device = "device"
    tick_period_s: float | None = None

    def __init__(self) -> None:
        self.port = PtyPort()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._link_path: str | None = None  # stable path (symlink) that survives unplug/replug
        self._link_dir: str | None = None
        self._plug_lock = threading.Lock()
        self._plug_generation = 0  # +1 on every unplug/replug: an I/O error across one is expected

    # -- subclass hooks -------------------------------------------------
    def on_rx(self, data: bytes, now_s: float) -> None:  # pragma: no cover - hook
        pass

    def tick(self, now_s: float) -> None:  # pragma: no cover - hook
        pass

    def settings(self) -> dict:
        """Settings a client needs (baud, ids...), printed by `glovity twin <device>`."""
        return {}

    # -- lifecycle --------------------------------------------------------
    @property
    def path(self) -> str:
        """The path a client opens: the stable symlink when enabled, else the pty itself."""
        if self._link_path is not None:
            return self._link_path
        if self.port.path is None:
            raise RuntimeError("twin not started")
        return self.port.path

    # -- fault injection shared by every twin ------------------------------
    def use_stable_path(self, link_path: str | None = None) -> str:
        """Serve through a symlink that keeps its name across unplug()/replug(), like a udev
        by-id path of a USB adapter (a pty's own number changes when it is recreated).
        Call before start(); returns the path."""
        if link_path is None:
            import tempfile

            self._link_dir = tempfile.mkdtemp(prefix=f"glovity-{self.device}-")
            link_path = os.path.join(self._link_dir, f"tty-{self.device}")
        self._link_path = link_path
        return link_path

    def _point_link(self) -> None:
        if self._link_path is None or self.port.path is None:
            return
        tmp = self._link_path + ".new"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(self.port.path, tmp)
        os.replace(tmp, self._link_path)  # atomic re-point

    def unplug(self) -> None:
        """The device vanishes: the pty closes (the client's reads and writes fail) and the path is gone."""
        with self._plug_lock:
            if self._link_path is not None:
                try:
                    os.unlink(self._link_path)
                except FileNotFoundError:
                    pass
            self._plug_generation += 1
            self.port.close()

    def replug(self) -> str:
        """The device comes back on the same (stable) path, with a fresh pty behind it."""
        with self._plug_lock:
            if not self.port.is_open:
                self._plug_generation += 1
                self.port.open()
            self._point_link()
            self.on_replug()
        return self.path

    def on_replug(self) -> None:  # pragma: no cover - hook
        """Subclass hook: reset protocol state as a power-cycled device would."""

    @property
    def plugged(self) -> bool:
        return self.port.is_open

    def inject_garbage(self, n_bytes: int, seed: int | None = None) -> int:
        """Send `n_bytes` of random bytes to the client (line noise, a babbling device)."""
        import random

        rng = random.Random(seed)
        return self.send(bytes(rng.randrange(256) for _ in range(n_bytes)))

    def info(self) -> dict:
        return {"device": self.device, "port": self.path, **self.settings()}

    def start(self) -> str:
        if self._thread is not None:
            return self.path
        self.port.open()
        self._point_link()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"twin-{self.device}", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.port.close()
        if self._link_path is not None:
            for path in (self._link_path, self._link_path + ".new"):
                try:
                    os.unlink(path)
                except OSError:
                    pass
            if self._link_dir is not None:
                try:
                    os.rmdir(self._link_dir)
                except OSError:
                    pass

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def send(self, data: bytes) -> int:
        """Bytes to the client; nothing (0) while unplugged."""
        if not self.port.is_open:
            return 0
        try:
            return self.port.write(data)
        except OSError:
            return 0  # unplugged under our feet

    def _run(self) -> None:
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if self.tick_period_s:
                    timeout = max(0.0, min(next_tick - now, 0.05))
                else:
                    timeout = 0.05
                if not self.port.is_open:  # unplugged: a dead device neither reads nor ticks
                    self._stop.wait(0.005)
                    next_tick = time.monotonic()
                    continue
                generation = self._plug_generation
                try:
                    data = self.port.read(timeout)
                except OSError:
                    if not self.port.is_open or generation != self._plug_generation:
                        continue  # unplugged (and maybe plugged again) while we waited on the old pty
                    raise
                now = time.monotonic()
                if data:
                    self.on_rx(data, now)
                if self.tick_period_s and now >= next_tick:
                    self.tick(now)
                    next_tick += self.tick_period_s
                    if next_tick < now - self.tick_period_s:
                        next_tick = now + self.tick_period_s  # fell far behind: do not burst
        except BaseException as exc:  # surfaced to tests and the CLI
            self.error = exc
            log.exception("twin %s crashed", self.device)


def serve_forever(twin, out=None) -> int:
    """Start `twin`, print one JSON line with its port and settings, serve until SIGINT/SIGTERM.

    Returns 130 when a signal stopped it (the exit code of every interrupted glovity command), 1 when
    the twin failed."""
    out = out or sys.stdout
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    old_int = signal.signal(signal.SIGINT, _stop)
    old_term = signal.signal(signal.SIGTERM, _stop)
    try:
        twin.start()
        out.write(json.dumps(twin.info()) + "\n")
        out.flush()
        while not done.wait(0.2):
            if getattr(twin, "error", None) is not None:
                print(f"glovity: twin {twin.device} failed: {twin.error}", file=sys.stderr)
                return 1
    finally:
        twin.stop()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    return 130
