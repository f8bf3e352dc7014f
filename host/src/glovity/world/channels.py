"""The twin process's local channels: JSON Lines over Unix stream sockets (local only by construction).

Three sockets in one private directory (mode 0700) whose paths the start-up line lists:

- `tracker.sock` (publish): one line per wrist pose sample, to every connected client:
  `{"seq": 17, "t_s": 12.345, "p": [x, y, z], "q": [w, x, y, z], "valid": true, "clutch": true}`
  t_s is the twin process's time.monotonic() when the pose was valid (CLOCK_MONOTONIC is one clock
  for every process on the machine); p in metres and q a unit quaternion, both in the tracker's own
  frame ("zup": x forward, y left, z up, the operator's room); valid false while tracking is lost;
  clutch is the operator's clutch (true: the arm should follow). A client that reads too slowly
  loses lines (the socket buffer is never allowed to block the publisher).
- `world.sock` (request/reply, and subscriptions): a request is one JSON object per line, each
  answered by one line; `{"get": "state"}` -> the world state (see `world_state()`),
  `{"subscribe": "state", "rate_hz": 30}` -> that state streamed on this connection at rate_hz until
  the client closes it.
- `control.sock` (request/reply): fault injection and queries (`WorldTwinHost.handle_control`):
  `{"inject": "unplug"|"replug"|"stall"|"resume"|"garbage", "device": ..., ...}`,
  `{"query": "status"|"operator"|"devices"}`, `{"operator": "start"|"stop", ...}`.

A reply to a bad request is `{"ok": false, "error": "..."}` naming the field; the connection stays open.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import tempfile
import threading
import time
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 65536


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj) -> bytes:
    return (json.dumps(obj, default=_json_default, allow_nan=False) + "\n").encode()


def make_channel_dir(prefix: str = "glovity-world-") -> str:
    d = tempfile.mkdtemp(prefix=prefix)
    os.chmod(d, 0o700)
    return d


class _UnixServer:
    """Accepts clients on a Unix socket path; each client gets `_serve_client(conn)` on its own thread."""

    name = "channel"

    def __init__(self, path: str) -> None:
        self.path = path
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._clients: list[socket.socket] = []
        self._clients_lock = threading.Lock()

    def start(self) -> str:
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(self.path)
        os.chmod(self.path, 0o600)
        s.listen(8)
        s.settimeout(0.2)
        self._sock = s
        self._stop.clear()
        self._thread = threading.Thread(target=self._accept_loop, name=f"chan-{self.name}", daemon=True)
        self._thread.start()
        return self.path

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            with self._clients_lock:
                self._clients.append(conn)
            self._on_connect(conn)

    def _on_connect(self, conn: socket.socket) -> None:
        threading.Thread(target=self._client_thread, args=(conn,), name=f"chan-{self.name}-client", daemon=True).start()

    def _client_thread(self, conn: socket.socket) -> None:
        try:
            self._serve_client(conn)
        except OSError:
            pass
        except Exception:  # a bug in a handler must not take the twin process down
            log.exception("%s channel: client handler failed", self.name)
        finally:
            self._drop(conn)

    def _serve_client(self, conn: socket.socket) -> None:  # pragma: no cover - hook
        pass

    def _drop(self, conn: socket.socket) -> None:
        with self._clients_lock:
            if conn in self._clients:
                self._clients.remove(conn)
        try:
            conn.close()
        except OSError:
            pass

    @property
    def n_clients(self) -> int:
        with self._clients_lock:
            return len(self._clients)

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        with self._clients_lock:
            clients, self._clients = list(self._clients), []
        for c in clients:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass


class TrackerPublisher(_UnixServer):
    """The tracker channel: `publish(p, q, valid, clutch)` sends one line to every client.

    Faults (the tracker's own, for the host's staleness tests): `stall(on)` publishes nothing
    (the channel goes quiet); `force_invalid(on)` publishes valid=false (tracking lost)."""

    name = "tracker"

    def __init__(self, path: str) -> None:
        super().__init__(path)
        self.seq = 0
        self.stalled = False
        self.invalid = False
        self.dropped_lines = 0
        self.last: dict | None = None

    def _on_connect(self, conn: socket.socket) -> None:
        conn.setblocking(False)  # publish() never waits on a client

    def publish(self, position_m, quat_wxyz, valid: bool = True, clutch: bool = False, t_s: float | None = None):
        p = [float(v) for v in position_m]
        q = [float(v) for v in quat_wxyz]
        ok = bool(valid) and not self.invalid and all(math.isfinite(v) for v in p + q)
        self.seq += 1
        msg = {
            "seq": self.seq,
            "t_s": time.monotonic() if t_s is None else float(t_s),
            "p": p if ok else [0.0, 0.0, 0.0],
            "q": q if ok else [1.0, 0.0, 0.0, 0.0],
            "valid": ok,
            "clutch": bool(clutch),
        }
        self.last = msg
        if self.stalled:
            return msg
        line = dumps(msg)
        with self._clients_lock:
            clients = list(self._clients)
        for c in clients:
            try:
                n = c.send(line)
                if n < len(line):
                    self.dropped_lines += 1  # a partial line: the client's parser drops it and resyncs
            except BlockingIOError:
                self.dropped_lines += 1
            except OSError:
                self._drop(c)
        return msg


class RequestServer(_UnixServer):
    """Request/reply JSON Lines: `handler(msg: dict) -> dict` answers each line. A handler may return
    `("stream", fn, rate_hz)` to turn the connection into a stream of fn() at rate_hz."""

    def __init__(self, path: str, handler: Callable[[dict], object], name: str = "request") -> None:
        super().__init__(path)
        self.handler = handler
        self.name = name
        self.requests = 0

    def _serve_client(self, conn: socket.socket) -> None:
        buf = b""
        conn.settimeout(0.2)
        while not self._stop.is_set():
            try:
                chunk = conn.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return
            buf += chunk
            if len(buf) > MAX_LINE_BYTES and b"\n" not in buf:
                conn.sendall(dumps({"ok": False, "error": f"request longer than {MAX_LINE_BYTES} bytes"}))
                buf = b""
                continue
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                if not line.strip():
                    continue
                reply = self._answer(line)
                if isinstance(reply, tuple) and reply and reply[0] == "stream":
                    self._stream(conn, reply[1], reply[2])
                    return
                conn.sendall(dumps(reply))

    def _answer(self, line: bytes):
        self.requests += 1
        try:
            msg = json.loads(line)
        except ValueError as exc:
            return {"ok": False, "error": f"not a JSON line: {exc}"}
        if not isinstance(msg, dict):
            return {"ok": False, "error": 'a request is a JSON object, e.g. {"query": "status"}'}
        try:
            return self.handler(msg)
        except (KeyError, ValueError, TypeError) as exc:
            return {"ok": False, "error": str(exc)}

    def _stream(self, conn: socket.socket, fn: Callable[[], dict], rate_hz: float) -> None:
        period = 1.0 / rate_hz
        nxt = time.monotonic()
        conn.settimeout(1.0)
        while not self._stop.is_set():
            conn.sendall(dumps(fn()))
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:
                nxt, delay = time.monotonic(), 0.0
            self._stop.wait(max(0.0, delay))


# -- clients (the host side) ---------------------------------------------------------------------


class ChannelError(ConnectionError):
    pass


class RequestClient:
    """A blocking JSON Lines client of a RequestServer (world.sock, control.sock)."""

    def __init__(self, path: str, timeout_s: float = 2.0, name: str = "world twin channel") -> None:
        self.path = path
        self.timeout_s = timeout_s
        self.name = name
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()

    def connect(self) -> RequestClient:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(self.timeout_s)
        try:
            s.connect(self.path)
        except OSError as exc:
            s.close()
            raise ChannelError(
                f"{self.name} {self.path}: cannot connect ({exc}); is `glovity twin world` running?"
            ) from exc
        self._sock = s
        return self

    def request(self, msg: dict) -> dict:
        with self._lock:
            if self._sock is None:
                self.connect()
            try:
                self._sock.sendall(dumps(msg))
                return json.loads(self._readline())
            except OSError as exc:
                self.close()
                raise ChannelError(f"{self.name} {self.path}: {exc}") from exc

    def _readline(self) -> bytes:
        while b"\n" not in self._buf:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ChannelError(f"{self.name} {self.path}: the twin closed the connection")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None
        self._buf = b""

    def __enter__(self) -> RequestClient:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()


class WorldStateClient(RequestClient):
    """world.sock: `get()` -> the world state dict; `subscribe(rate_hz, fn)` streams it to fn on a thread."""

    def __init__(self, path: str, timeout_s: float = 2.0) -> None:
        super().__init__(path, timeout_s, "world state channel")
        self._sub_thread: threading.Thread | None = None
        self._sub_stop = threading.Event()
        self.latest: dict | None = None

    def get(self) -> dict:
        return self.request({"get": "state"})

    def subscribe(self, rate_hz: float = 30.0, fn: Callable[[dict], None] | None = None) -> None:
        """Stream the state on a second connection; each one lands in `latest` (and fn)."""
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(self.timeout_s)
        s.connect(self.path)
        s.sendall(dumps({"subscribe": "state", "rate_hz": rate_hz}))
        self._sub_stop.clear()

        def run() -> None:
            buf = b""
            try:
                while not self._sub_stop.is_set():
                    try:
                        chunk = s.recv(1 << 20)
                    except TimeoutError:
                        continue
                    if not chunk:
                        return
                    buf += chunk
                    while b"\n" in buf:
                        line, buf = buf.split(b"\n", 1)
                        st = json.loads(line)
                        self.latest = st
                        if fn is not None:
                            fn(st)
            except OSError:
                return
            finally:
                s.close()

        self._sub_thread = threading.Thread(target=run, name="world-state-sub", daemon=True)
        self._sub_thread.start()

    def close(self) -> None:
        self._sub_stop.set()
        if self._sub_thread is not None:
            self._sub_thread.join(1.0)
            self._sub_thread = None
        super().close()


class ControlClient(RequestClient):
    """control.sock: `inject(fault, device, **kw)`, `query(what)`, `operator(cmd, **kw)`."""

    def __init__(self, path: str, timeout_s: float = 5.0) -> None:
        super().__init__(path, timeout_s, "world twin control channel")

    def inject(self, fault: str, device: str, **kw) -> dict:
        return self.request({"inject": fault, "device": device, **kw})

    def query(self, what: str) -> dict:
        return self.request({"query": what})

    def operator(self, cmd: str, **kw) -> dict:
        return self.request({"operator": cmd, **kw})
