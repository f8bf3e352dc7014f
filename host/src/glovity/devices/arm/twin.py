"""UR controller twin: the RTDE (30004), dashboard (29999) and script (30003) ports of a UR5e
controller on a loopback address, so the real ur_rtde package connects to it unchanged.

Two clocks (choose with URTwinConfig.own_clock):
  - standalone (own_clock=True, `glovity twin ur`): one thread serves the sockets and runs the
    2 ms controller period itself;
  - hosted (own_clock=False, the MuJoCo world): the thread only serves the sockets; the host
    calls `tick(now_s)` from its own loop (for example after every physics step) and the twin
    runs the whole controller periods up to now_s, then sends one data package.

ur_rtde's constructors hold the Python GIL while they wait for the controller's answers, so the
twin must not share a process with an RTDEControlInterface/RTDEReceiveInterface: tests and the
world run it in a process of its own (`glovity twin ur`, `glovity twin world`).

Fault injection (`inject_*`): connection drop, stalled stream, protective stop, emergency stop,
contact (through the kinematic backend). The standalone CLI also takes them as JSON lines on stdin.
"""

from __future__ import annotations

import errno
import logging
import random
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

from glovity.devices.arm import rtde_wire as w
from glovity.devices.arm.backend import ArmBackend
from glovity.devices.arm.kinematic import KinematicArm
from glovity.devices.arm.twin_controller import URController, URTwinConfig
from glovity.errors import DeviceError

log = logging.getLogger(__name__)

MAX_PENDING_BYTES = 256 * 1024  # a client that stops reading loses data packages, never the framing
MAX_CATCH_UP_PERIODS = 25


@dataclass
class _Client:
    sock: socket.socket
    kind: str
    peer: str
    out: bytearray = field(default_factory=bytearray)
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: bool = False


@dataclass
class _RtdeClient(_Client):
    reader: w.MessageReader = field(default_factory=w.MessageReader)
    version: int = 0
    outputs: list = field(default_factory=list)  # [Recipe]
    inputs: dict = field(default_factory=dict)  # id -> Recipe
    next_output_id: int = 1
    next_input_id: int = 1
    started: bool = False
    dropped_packages: int = 0
    bad_messages: int = 0


@dataclass
class _LineClient(_Client):
    buf: bytearray = field(default_factory=bytearray)
    program: list | None = None  # script port: lines of a program being received


class URTwin:
    """The UR controller twin; `start()` binds the three ports and returns `info()`."""

    device = "ur5e"

    def __init__(self, config: URTwinConfig | None = None, backend: ArmBackend | None = None):
        self.config = config or URTwinConfig()
        self.config.validate()
        self.backend = backend if backend is not None else KinematicArm(self.config.q_start_rad)
        self.address = self.config.address
        self.lock = threading.RLock()
        self.controller = URController(self.config, self.backend)
        self.error: str | None = None
        self._sel: selectors.BaseSelector | None = None
        self._listeners: list[socket.socket] = []
        self._clients: list[_Client] = []
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._stall_until = 0.0
        self._last_tick_s: float | None = None
        self._package_period = 1
        self._unhook = None  # host_on_backend: removes the world step hook
        self.packages_sent = 0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> dict:
        self._bind()
        self._running.set()
        self._thread = threading.Thread(target=self._run, name=f"ur-twin-{self.address}", daemon=True)
        self._thread.start()
        return self.info()

    def stop(self) -> None:
        unhook, self._unhook = self._unhook, None
        if unhook is not None:
            unhook()
        self._running.clear()
        if self._thread is not None:
            self._thread.join(2.0)
        with self.lock:
            for c in list(self._clients):
                self._close(c)
            for s in self._listeners:
                s.close()
            self._listeners = []
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def info(self) -> dict:
        c = self.config
        return {
            "device": self.device,
            "address": self.address,
            "ports": {"rtde": c.rtde_port, "dashboard": c.dashboard_port, "script": c.script_port},
            "controller_version": c.version_string,
            "serial_number": c.serial_number,
            "rate_hz": round(1.0 / c.period_s),
            "clock": "own" if c.own_clock else "hosted",
            "remote_control": c.remote_control,
        }

    def _bind(self) -> None:
        c = self.config
        if c.address == "auto":
            candidates = [f"127.0.0.{i}" for i in random.sample(range(2, 255), 253)]
        else:
            candidates = [c.address]
        last: OSError | None = None
        for addr in candidates:
            socks = []
            try:
                for port in (c.rtde_port, c.dashboard_port, c.script_port):
                    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                    socks.append(s)
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    s.bind((addr, port))
                    s.listen(8)
                    s.setblocking(False)
            except OSError as exc:
                for s in socks:
                    s.close()
                last = exc
                if exc.errno in (errno.EADDRINUSE, errno.EACCES) and c.address == "auto":
                    continue
                raise DeviceError(
                    f"UR twin: cannot listen on {addr} ports {c.rtde_port}/{c.dashboard_port}/{c.script_port}: "
                    f"{exc.strerror}. Another twin or controller may hold that address: pick another 127.0.0.x "
                    "(--address) or use --address auto"
                ) from exc
            self.address = addr
            self._listeners = socks
            self._sel = selectors.DefaultSelector()
            for s, kind in zip(socks, ("rtde", "dashboard", "script")):
                self._sel.register(s, selectors.EVENT_READ, ("listen", kind))
            return
        raise DeviceError(f"UR twin: no free 127.0.0.x address for ports 30004/29999/30003 ({last})")

    # -- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            period = self.config.period_s
            next_t = time.monotonic() + period
            while self._running.is_set():
                if self.config.own_clock:
                    timeout = max(0.0, next_t - time.monotonic())
                else:
                    timeout = 0.02
                for key, _ in self._sel.select(timeout):
                    self._on_event(key)
                if self.config.own_clock:
                    now = time.monotonic()
                    if now >= next_t:
                        n = int((now - next_t) / period) + 1
                        if n > MAX_CATCH_UP_PERIODS:  # far behind (suspended, overloaded): skip ahead
                            next_t = now + period
                            n = 1
                        else:
                            next_t += n * period
                        self._run_periods(n)
        except Exception as exc:  # noqa: BLE001 - reported through .error like every twin
            log.exception("UR twin %s failed", self.address)
            self.error = f"{type(exc).__name__}: {exc}"

    def tick(self, now_s: float) -> None:
        """Hosted clock: run the controller periods up to now_s (seconds, any monotonic clock)."""
        if self.config.own_clock:
            raise DeviceError("UR twin: tick() is for a hosted twin (URTwinConfig.own_clock=False)")
        period = self.config.period_s
        if self._last_tick_s is None:
            self._last_tick_s = now_s - period
        n = int((now_s - self._last_tick_s) / period + 1e-9)
        if n <= 0:
            return
        self._last_tick_s += n * period
        if n > MAX_CATCH_UP_PERIODS:
            n = MAX_CATCH_UP_PERIODS
            self._last_tick_s = now_s
        self._run_periods(n)

    def _run_periods(self, n: int) -> None:
        t0 = time.perf_counter()
        with self.lock:
            ctrl = self.controller
            for _ in range(n):
                ctrl.tick()
            ctrl.execution_time_s = (time.perf_counter() - t0) / n
            if time.monotonic() < self._stall_until:
                return
            cache: dict = {}
            for c in self._clients:
                if not isinstance(c, _RtdeClient) or not c.started or c.closed:
                    continue
                for r in c.outputs:
                    every = max(1, round((1.0 / self.config.period_s) / max(r.frequency_hz, 1e-6)))
                    if ctrl.ticks % every >= n and every > 1:
                        continue
                    payload = r.pack(ctrl.output_values(r.names, cache))
                    if self._send(c, w.pack_message(w.DATA_PACKAGE, payload), droppable=True):
                        self.packages_sent += 1

    # -- sockets -------------------------------------------------------------------------
    def _on_event(self, key) -> None:
        tag = key.data
        if tag[0] == "listen":
            try:
                sock, peer = key.fileobj.accept()
            except BlockingIOError:
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            kind = tag[1]
            peer_s = f"{peer[0]}:{peer[1]}"
            client: _Client = _RtdeClient(sock, kind, peer_s) if kind == "rtde" else _LineClient(sock, kind, peer_s)
            with self.lock:
                self._clients.append(client)
            self._sel.register(sock, selectors.EVENT_READ, ("client", client))
            log.debug("UR twin %s: %s client %s connected", self.address, kind, peer_s)
            if kind == "dashboard":
                self._send(client, b"Connected: Universal Robots Dashboard Server\n")
            return
        client = tag[1]
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            with self.lock:
                self._close(client)
            return
        with self.lock:
            if client.kind == "rtde":
                self._on_rtde(client, data)
            elif client.kind == "dashboard":
                self._on_dashboard(client, data)
            else:
                self._on_script(client, data)
            self._flush(client)

    def _send(self, c: _Client, data: bytes, droppable: bool = False) -> bool:
        with c.lock:
            if c.closed:
                return False
            if c.out:
                if droppable:
                    if isinstance(c, _RtdeClient):
                        c.dropped_packages += 1
                    self._flush_locked(c)
                    return False
                if len(c.out) > MAX_PENDING_BYTES:
                    return False
                c.out += data
                self._flush_locked(c)
                return True
            try:
                n = c.sock.send(data)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                c.closed = True
                return False
            if n < len(data):
                c.out += data[n:]
            return True

    def _flush(self, c: _Client) -> None:
        with c.lock:
            self._flush_locked(c)

    def _flush_locked(self, c: _Client) -> None:
        if not c.out or c.closed:
            return
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            c.closed = True
            return
        del c.out[:n]

    def _close(self, c: _Client) -> None:
        if c in self._clients:
            self._clients.remove(c)
        c.closed = True
        try:
            if self._sel is not None:
                self._sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        try:
            c.sock.close()
        except OSError:
            pass
        log.debug("UR twin %s: %s client %s closed", self.address, c.kind, c.peer)

    def _alive(self, c: _Client) -> bool:
        """A peer may have closed without our loop noticing yet: peek for EOF."""
        if c.closed:
            return False
        try:
            return c.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) != b""
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False

    # -- RTDE --------------------------------------------------------------------------------
    def _on_rtde(self, c: _RtdeClient, data: bytes) -> None:
        for msg_type, payload in c.reader.feed(data):
            self._rtde_message(c, msg_type, payload)
        if c.reader.broken:
            log.warning("UR twin %s: RTDE client %s sent a size below the header: closing", self.address, c.peer)
            self._close(c)

    def _reply(self, c: _RtdeClient, msg_type: int, payload: bytes) -> None:
        self._send(c, w.pack_message(msg_type, payload))

    def _rtde_message(self, c: _RtdeClient, t: int, p: bytes) -> None:
        ctrl = self.controller
        if t == w.REQUEST_PROTOCOL_VERSION:
            version = struct.unpack(">H", p[:2])[0] if len(p) >= 2 else 0
            ok = version == w.PROTOCOL_VERSION
            c.version = version if ok else 0
            if not ok:
                log.warning("UR twin %s: RTDE client asked for protocol %d; only 2 is served", self.address, version)
            self._reply(c, t, bytes([1 if ok else 0]))
        elif t == w.GET_URCONTROL_VERSION:
            self._reply(c, t, struct.pack(">IIII", *self.config.controller_version))
        elif t == w.SETUP_OUTPUTS:
            if len(p) < 8:
                c.bad_messages += 1
                return
            freq = struct.unpack(">d", p[:8])[0]
            names = w.parse_names(p[8:])
            types = [w.OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            if "NOT_FOUND" in types or not names:
                missing = [n for n, ty in zip(names, types) if ty == "NOT_FOUND"]
                log.warning("UR twin %s: output recipe with unknown variables %s", self.address, missing)
                self._reply(c, t, w.recipe_reply(0, types))
                return
            max_hz = 1.0 / self.config.period_s
            r = w.Recipe(c.next_output_id, names, types, min(max(freq, 1.0), max_hz))
            c.next_output_id += 1
            c.outputs.append(r)
            self._reply(c, t, w.recipe_reply(r.recipe_id, types))
        elif t == w.SETUP_INPUTS:
            names = w.parse_names(p)
            busy = {
                n
                for o in self._clients
                if o is not c and isinstance(o, _RtdeClient) and o.inputs and self._alive(o)
                for r in o.inputs.values()
                for n in r.names
            }
            types = [
                ("IN_USE" if n in busy else w.INPUT_TYPES[n]) if n in w.INPUT_TYPES else "NOT_FOUND" for n in names
            ]
            if "NOT_FOUND" in types or "IN_USE" in types or not names:
                self._reply(c, t, w.recipe_reply(0, types))
                return
            r = w.Recipe(c.next_input_id, names, types)
            c.inputs[r.recipe_id] = r
            c.next_input_id += 1
            self._reply(c, t, w.recipe_reply(r.recipe_id, types))
        elif t == w.START:
            c.started = True
            self._reply(c, t, b"\x01")
        elif t == w.PAUSE:
            c.started = False
            self._reply(c, t, b"\x01")
        elif t == w.DATA_PACKAGE:
            r = c.inputs.get(p[0]) if p else None
            # A longer package than its recipe is read up to the recipe's size: ur_rtde's
            # getForwardKinematics(q, zeros) sends 12 doubles on a 6-double recipe.
            if r is None or len(p) < r.size:
                c.bad_messages += 1
                if c.bad_messages in (1, 100, 10000):
                    log.warning(
                        "UR twin %s: dropped a data package from %s (recipe %s, %d bytes)",
                        self.address,
                        c.peer,
                        p[0] if p else None,
                        len(p),
                    )
                return
            ctrl.apply_inputs(r.unpack(p[: r.size]))
        else:
            c.bad_messages += 1

    # -- dashboard and script ports --------------------------------------------------------
    def _lines(self, c: _LineClient, data: bytes) -> list[str]:
        c.buf += data
        out = []
        while b"\n" in c.buf:
            line, _, rest = bytes(c.buf).partition(b"\n")
            c.buf = bytearray(rest)
            out.append(line.decode("utf-8", errors="replace").rstrip("\r"))
        return out

    def _on_dashboard(self, c: _LineClient, data: bytes) -> None:
        for line in self._lines(c, data):
            if not line.strip():
                continue
            reply, close = self.controller.dashboard(line, remote_check=True)
            self._send(c, reply.encode() + b"\n")
            if close:
                self._flush(c)
                self._close(c)
                return

    def _on_script(self, c: _LineClient, data: bytes) -> None:
        for line in self._lines(c, data):
            if c.program is None:
                if line.startswith("def ") or line.startswith("sec "):
                    c.program = [line]
                elif line.strip():
                    self.controller.not_emulated(f"one-line URScript {line.strip()[:60]!r} on the script port")
                continue
            c.program.append(line)
            if line.rstrip() == "end":
                text = "\n".join(c.program) + "\n"
                c.program = None
                self.controller.load_program(text)

    # -- fault injection ---------------------------------------------------------------------
    def inject_drop(self) -> int:
        """Close every client connection (a cable pulled and plugged back): returns how many."""
        with self.lock:
            n = len(self._clients)
            for c in list(self._clients):
                self._close(c)
            self.controller.note(f"fault injected: dropped {n} connections")
            return n

    def inject_stall(self, duration_s: float) -> None:
        """Stop sending RTDE data packages for duration_s (sockets stay open)."""
        with self.lock:
            self._stall_until = time.monotonic() + duration_s
            self.controller.note(f"fault injected: RTDE stream stalled for {duration_s:g} s")

    def inject_protective_stop(self, reason: str = "fault injected") -> None:
        with self.lock:
            self.controller.protective_stop(reason)

    def inject_emergency_stop(self) -> None:
        with self.lock:
            self.controller.emergency_stop("fault injected: emergency stop pressed")

    def release_emergency_stop(self) -> None:
        with self.lock:
            self.controller.release_emergency_stop()

    def inject_contact(self, tcp_wrench_base=None, contact_force_n: float | None = None) -> None:
        """A contact on the kinematic backend (no effect on another backend: the world has real contacts)."""
        set_contact = getattr(self.backend, "set_contact", None)
        if set_contact is None:
            raise DeviceError("UR twin: this backend has its own contacts; inject_contact works on the kinematic arm")
        set_contact(tcp_wrench_base, contact_force_n)

    def stats(self) -> dict:
        with self.lock:
            ctrl = self.controller
            return {
                "ticks": ctrl.ticks,
                "time_s": ctrl.time_s,
                "packages_sent": self.packages_sent,
                "clients": [c.kind for c in self._clients],
                "dropped_packages": sum(c.dropped_packages for c in self._clients if isinstance(c, _RtdeClient)),
                "program_running": ctrl.program_running,
                "safety_mode": ctrl.safety_mode,
                "robot_mode": ctrl.robot_mode,
            }


def host_on_backend(backend: ArmBackend, address: str = "127.0.0.1", **config) -> URTwin:
    """The UR controller twin on another backend (the MuJoCo world's arm), started on `address`.

    When the backend has a `world` with `add_step_hook(fn(model, data))` (glovity.world), the
    controller runs inside the physics loop on simulated time: the hook calls `tick(data.time)`
    before every physics step, so one 2 ms controller period passes per 2 ms of physics, and a
    world that runs slow (or faster than real time) keeps the controller in step with it. Any
    other backend gets the twin's own clock. `stop()` removes the hook. Extra keyword arguments
    are URTwinConfig fields.
    """
    world = getattr(backend, "world", None)
    add_hook = getattr(world, "add_step_hook", None)
    twin = URTwin(URTwinConfig(address=address, own_clock=add_hook is None, **config), backend)
    twin.start()
    if add_hook is not None:

        def hook(model, data) -> None:
            twin.tick(float(data.time))

        add_hook(hook)
        twin._unhook = lambda: world.remove_step_hook(hook)
    return twin


def serve(twin: URTwin, inp=None, out=None) -> int:
    """Start `twin`, print one JSON line with its address and ports, serve until SIGINT/SIGTERM.

    When stdin is a pipe, each JSON line on it is a fault injection or a query, answered with one
    JSON line (and the end of the pipe stops the twin):
      {"inject": "drop"} | {"inject": "stall", "duration_s": 2} | {"inject": "protective_stop"}
      {"inject": "emergency_stop"} | {"inject": "release_emergency_stop"}
      {"inject": "contact", "force_n": 200} (or "wrench": [fx, fy, fz, tx, ty, tz], base axes)
      {"query": "stats"} | {"query": "events"}
    """
    import json
    import select
    import signal
    import sys

    inp = inp if inp is not None else sys.stdin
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
        # Commands come on a pipe only (the test harness, a supervisor): a terminal is never read
        # (a background `glovity twin ur &` would be stopped by SIGTTIN), and /dev/null is ignored.
        # The end of the pipe means the controlling process is gone: the twin exits with it.
        stdin_pipe = inp is not None and not inp.closed and _is_pipe(inp)
        stdin_ok = stdin_pipe
        while not done.is_set():
            if twin.error is not None:
                print(f"glovity: twin ur failed: {twin.error}", file=sys.stderr)
                return 1
            if not stdin_ok:
                done.wait(0.2)
                continue
            try:
                ready, _, _ = select.select([inp], [], [], 0.2)
            except (OSError, ValueError):
                stdin_ok = False
                continue
            if not ready:
                continue
            line = inp.readline()
            if not line:
                break  # the controlling process closed the pipe
            out.write(json.dumps(_command(twin, line)) + "\n")
            out.flush()
    finally:
        twin.stop()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    return 0


def _is_pipe(f) -> bool:
    import os
    import stat

    try:
        return stat.S_ISFIFO(os.fstat(f.fileno()).st_mode)
    except (OSError, ValueError, AttributeError):
        return False


def _command(twin: URTwin, line: str) -> dict:
    import json

    try:
        msg = json.loads(line)
        if not isinstance(msg, dict):
            raise ValueError("expected a JSON object")
    except ValueError as exc:
        return {"ok": False, "error": f"not a JSON object: {exc}"}
    what = msg.get("inject")
    if what == "drop":
        return {"ok": True, "dropped": twin.inject_drop()}
    if what == "stall":
        twin.inject_stall(float(msg.get("duration_s", 1.0)))
        return {"ok": True}
    if what == "protective_stop":
        twin.inject_protective_stop(str(msg.get("reason", "fault injected")))
        return {"ok": True}
    if what == "emergency_stop":
        twin.inject_emergency_stop()
        return {"ok": True}
    if what == "release_emergency_stop":
        twin.release_emergency_stop()
        return {"ok": True}
    if what == "contact":
        try:
            twin.inject_contact(msg.get("wrench"), msg.get("force_n"))
        except DeviceError as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True}
    q = msg.get("query")
    if q == "stats":
        return {"ok": True, **twin.stats()}
    if q == "events":
        with twin.lock:
            return {"ok": True, "events": [[round(t, 4), e] for t, e in twin.controller.events]}
    return {
        "ok": False,
        "error": f"unknown command {msg!r} (inject: drop, stall, protective_stop, "
        "emergency_stop, release_emergency_stop, contact; query: stats, events)",
    }


class URTwinProcess:
    """`glovity twin ur` in a process of its own (ur_rtde cannot share a process with the twin),
    with its stdin fault-injection channel: `inject("stall", duration_s=1)`, `query("stats")`."""

    def __init__(self, address: str = "auto", args: list[str] | None = None):
        self.address = address
        self.args = list(args or [])
        self.proc = None
        self.info: dict = {}

    def start(self, timeout_s: float = 30.0) -> URTwinProcess:
        import json
        import os
        import select
        import subprocess
        import sys

        cmd = [sys.executable, "-m", "glovity", "twin", "ur", "--address", self.address, *self.args]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if r:
                line = self.proc.stdout.readline()
                if line:
                    self.info = json.loads(line)
                    self.address = self.info["address"]
                    return self
            if self.proc.poll() is not None:
                break
        err = self.proc.stderr.read() if self.proc.poll() is not None else ""
        self.kill()
        raise DeviceError(f"UR twin did not start ({' '.join(cmd)}): {err.strip()[-500:]}")

    def _request(self, msg: dict, timeout_s: float = 5.0) -> dict:
        import json
        import select

        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if r:
                line = self.proc.stdout.readline()
                if not line:
                    break
                return json.loads(line)
        raise DeviceError(f"UR twin at {self.address} did not answer {msg}")

    def inject(self, fault: str, **kw) -> dict:
        return self._request({"inject": fault, **kw})

    def query(self, what: str) -> dict:
        return self._request({"query": what})

    def stop(self, timeout_s: float = 5.0) -> None:
        import subprocess

        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)

    def __enter__(self) -> URTwinProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
