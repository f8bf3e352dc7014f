"""GloveLink: the host's end of the glove protocol.

Opens the glove's USB CDC port exclusively (`devices.ports.open_serial`: a
second program on the same glove is refused with the first one's PID), reads
on its own thread, resynchronises after garbage (REPL banners, tracebacks),
drops and counts corrupt frames, counts sequence gaps, unwraps the device
clock, handshakes the protocol version, and reports through the shared fault
model (`self.health`, devices/health.py):

- LOST: the port failed (the transport's errors only: SerialException, OSError,
  termios errors); the message names the port and the fix, and the link
  reopens the same path when it returns (then OK again, a `recoveries` count);
- STALE: no STATE frame for `stale_after_s`; OK again with the next one;
- FAULT: the glove speaks another protocol major (message names both and
  `make deploy`);
- CLOSED after close().

Replies are matched to the request that asked for them: only a reply whose
(type, seq) a caller is waiting for is kept; late and unsolicited replies are
dropped and counted, so nothing accumulates. Statistics are updated under a
lock and read as a copy (`stats`).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Sequence

import serial

from glovity.config import bounded, check_fields
from glovity.devices import usb
from glovity.devices.health import Health, HealthSnapshot, LinkState
from glovity.devices.ports import open_serial
from glovity.errors import DeviceBusy, DeviceError, DeviceNotFound, ProtocolVersionError
from glovity.protocol import codec

try:
    import termios

    _TRANSPORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # pragma: no cover - not POSIX
    _TRANSPORT_ERRORS = (serial.SerialException, OSError)

log = logging.getLogger(__name__)

DEVICE = "glove"
FINGERS = ("index", "middle", "ring", "little")
IMUS = codec.IMU_NAMES  # hand, thumb, index, middle, ring, little (bit order of imu_ok)
ERMS = codec.ERM_NAMES  # thumb, index, middle, ring, little
RESULTS = {int(k): v for k, v in codec.RESULT_TEXT.items()}
CALIBRATE = codec.CalibrateStep  # CALIBRATE steps: OPEN, PINCHED, APPLY, CANCEL
MAX_PENDING = 64  # outstanding commands at once (each waits for its own reply)

_STATE = codec.MESSAGES["STATE"]
_IDX = {n: i for i, n in enumerate(_STATE.field_names)}
_FIX_OPEN = (
    "Check the cable, that no other program (mpremote, a serial monitor) holds the port, "
    "and your permissions (dialout group)"
)


@dataclass(frozen=True)
class GloveState:
    seq: int  # unwrapped frame sequence number
    t_device_s: float  # device timestamp, unwrapped (ticks_us wraps at 2**30)
    t_host_s: float  # time.monotonic() at arrival of the frame
    bend_deg: tuple[float, float, float, float]  # index, middle, ring, little
    thumb_bend_deg: float
    thumb_rot_deg: float
    pinch: float  # 0..1
    hall_uv: int
    imu_ok: tuple[bool, ...]  # hand, thumb, index, middle, ring, little
    erm_duty: tuple[float, ...]  # thumb, index, middle, ring, little, 0..1
    loop_us: int
    overruns: int
    flags: int
    # bound of the thumb-rotation drift since its last reference (pinch, flat hand, gravity)
    thumb_rot_drift_deg: float = 0.0
    # a newer STATE frame came in the same read (the reader was late): record it, do not command from it
    superseded: bool = False

    def as_dict(self) -> dict:
        return {
            "seq": self.seq,
            "t_device_s": round(self.t_device_s, 6),
            "t_host_s": round(self.t_host_s, 6),
            "bend_deg": dict(zip(FINGERS, self.bend_deg)),
            "thumb_bend_deg": self.thumb_bend_deg,
            "thumb_rot_deg": self.thumb_rot_deg,
            "pinch": self.pinch,
            "hall_uv": self.hall_uv,
            "imu_ok": dict(zip(IMUS, self.imu_ok)),
            "erm_duty": dict(zip(ERMS, self.erm_duty)),
            "loop_us": self.loop_us,
            "overruns": self.overruns,
            "flags": self.flags,
            "thumb_rot_drift_deg": self.thumb_rot_drift_deg,
        }


@dataclass(frozen=True)
class GloveInfo:
    port: str
    glove_id: str
    proto: tuple[int, int]
    firmware: tuple[int, int, int]


@dataclass
class GloveLinkConfig:
    port: str | None = None  # path or pyserial URL; None: find by USB VID:PID
    baud: int = bounded(115200, 300, 12_000_000, "baud")  # ignored by USB CDC, used by serial adapters
    handshake: bool = True  # PING/VERSION before streaming is trusted
    handshake_timeout_s: float = bounded(2.0, 0.05, 60.0, "s")
    reconnect: bool = True
    reconnect_interval_s: float = bounded(0.2, 0.01, 10.0, "s")  # a failed reopen is one cheap open() call
    # no STATE for this long = stale; bounded above so a typo cannot switch the staleness watch off
    stale_after_s: float = bounded(0.1, 0.005, 2.0, "s")
    command_timeout_s: float = bounded(1.0, 0.05, 60.0, "s")

    def validate(self) -> None:
        """Every number finite and inside its bounds; raises ConfigError naming the field."""
        check_fields(self, "glove")


class CommandError(DeviceError):
    """The glove refused a command; `result` is its result code (codec.Result)."""

    def __init__(self, message: str, result: int = 0):
        super().__init__(message)
        self.result = result

    @property
    def bad_input(self) -> bool:
        """The user's value or key was refused (exit code 2), not a device failure."""
        return self.result in (codec.Result.BAD_ARGUMENT, codec.Result.UNKNOWN_KEY)


@dataclass
class _Stats:
    frames: int = 0
    states: int = 0
    gaps: int = 0
    missing_frames: int = 0
    reconnects: int = 0
    rx_bytes: int = 0
    logs: int = 0
    late_replies: int = 0  # replies nobody waited for (late or unsolicited): dropped
    arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4000))
    offsets: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))


def state_from_decoded(
    d: codec.Decoded, seq: int, t_device_s: float, t_host_s: float, superseded: bool = False
) -> GloveState:
    v = d.values
    i = _IDX
    return GloveState(
        seq=seq,
        t_device_s=t_device_s,
        t_host_s=t_host_s,
        bend_deg=(
            v[i["bend_index"]] / 100.0,
            v[i["bend_middle"]] / 100.0,
            v[i["bend_ring"]] / 100.0,
            v[i["bend_little"]] / 100.0,
        ),
        thumb_bend_deg=v[i["thumb_bend"]] / 100.0,
        thumb_rot_deg=v[i["thumb_rot"]] / 100.0,
        pinch=v[i["pinch"]] / 10000.0,
        hall_uv=v[i["hall_uv"]],
        imu_ok=tuple(bool(v[i["imu_ok"]] >> k & 1) for k in range(len(IMUS))),
        erm_duty=(
            v[i["erm_thumb"]] / 255.0,
            v[i["erm_index"]] / 255.0,
            v[i["erm_middle"]] / 255.0,
            v[i["erm_ring"]] / 255.0,
            v[i["erm_little"]] / 255.0,
        ),
        loop_us=v[i["loop_us"]],
        overruns=v[i["overruns"]],
        flags=v[i["flags"]],
        thumb_rot_drift_deg=v[i["thumb_rot_drift"]] / 100.0,
        superseded=superseded,
    )


class GloveLink:
    """Host end of the glove link. No I/O until connect()."""

    def __init__(self, config: GloveLinkConfig | None = None):
        self.config = config or GloveLinkConfig()
        self.config.validate()
        self._ser: serial.SerialBase | None = None
        self._port: str | None = self.config.port
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wlock = threading.Lock()
        self._cv = threading.Condition()
        self._slock = threading.Lock()  # the reader's counters and the decoder
        self._decoder = codec.StreamDecoder()
        self._latest: GloveState | None = None
        self._listeners: list[Callable[[GloveState], None]] = []
        self._pending: set[tuple[str, int]] = set()  # replies someone waits for
        self._replies: dict[tuple[str, int], codec.Decoded] = {}  # only keys in _pending
        self._status: codec.Decoded | None = None
        self._status_wanted = False
        self._logs: collections.deque = collections.deque(maxlen=200)
        self._tx_seq = 0
        self._seq_unwrapped: int | None = None
        self._t_unwrapped: int | None = None
        self._stats = _Stats()
        self._info: GloveInfo | None = None
        self._fatal: BaseException | None = None
        self._connected = threading.Event()
        self._ok_since = 0.0  # monotonic time the link last became OK (start of the stale budget)
        self.health = Health(DEVICE, self.config.port or "")
        self._final: HealthSnapshot | None = None

    # -- lifecycle ----------------------------------------------------------
    @property
    def port(self) -> str | None:
        return self._port

    @property
    def info(self) -> GloveInfo | None:
        return self._info

    @property
    def glove_id(self) -> str:
        return self._info.glove_id if self._info else ""

    @property
    def is_connected(self) -> bool:
        return self._connected.is_set()

    def connect(self) -> None:
        if self._thread is not None:
            return
        self._port = usb.resolve_port(
            "glove",
            self.config.port,
            usb.GLOVE,
            "glove",
            "Is the glove flashed with MicroPython (make flash) and plugged in?",
        )
        self.health.set_port(self._port)
        self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name="glove-link", daemon=True)
        self._thread.start()
        if self.config.handshake:
            try:
                self.handshake()
            except BaseException:
                self.close()
                raise
        self._mark_ok()

    def _open(self) -> None:
        ser = open_serial(self._port, DEVICE, _FIX_OPEN, baudrate=self.config.baud, timeout=0.02, write_timeout=1.0)
        self._ser = ser
        with self._slock:
            self._decoder = codec.StreamDecoder()
        self._connected.set()

    def close(self) -> None:
        """Stop the reader and close the port (the glove's own watchdog stops the ERMs)."""
        if self._ser is not None and self._connected.is_set():
            try:
                self.send_haptics((0, 0, 0, 0, 0))
            except DeviceError:  # closing must not fail because the port already died
                pass
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._ser is not None:
            try:
                self._ser.close()
            except _TRANSPORT_ERRORS:
                pass
        self._ser = None
        self._connected.clear()
        if self.health.state is not LinkState.CLOSED:
            self._final = self.health.snapshot()
        self.health.closed()
        with self._cv:
            self._cv.notify_all()

    def __enter__(self) -> GloveLink:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- health -------------------------------------------------------------
    @property
    def final_health(self) -> HealthSnapshot:
        """The health as it was when close() was called (now, while open): `unrecovered` says whether
        the command using the link should end non-zero (lost or faulted and never back)."""
        if self._final is not None and self.health.state is LinkState.CLOSED:
            return self._final
        return self.health.snapshot()

    def _mark_ok(self) -> None:
        self._ok_since = time.monotonic()
        if self.health.state is not LinkState.FAULT:
            self.health.ok()

    def _lost(self, exc: BaseException) -> None:
        if self.config.reconnect:
            msg = (
                f"glove on {self._port} lost ({exc}); reconnecting when it comes back on the same path. "
                "Check the USB cable and that the glove is powered"
            )
        else:
            msg = f"glove on {self._port} lost ({exc}); reconnect is off: check the cable and restart the command"
        if self.health.state is not LinkState.FAULT:
            self.health.lost(msg)
        log.warning("%s", msg)

    def _fault(self, exc: BaseException) -> None:
        if self._fatal is None:
            self._fatal = exc
        self.health.fault(str(exc))

    def _check_stale(self, now: float) -> None:
        state = self.health.state
        if state not in (LinkState.OK, LinkState.STALE):
            return
        s = self._latest
        last = max(self._ok_since, s.t_host_s if s is not None else 0.0)
        age = now - last
        budget = self.config.stale_after_s
        if age > budget and state is LinkState.OK:
            self.health.stale(
                f"glove on {self._port}: no state frame for {age:.2f} s (budget {budget:g} s). Is the firmware "
                f"running? Check `glovity glove monitor --port {self._port}`"
            )

    # -- reading ------------------------------------------------------------
    def _reader(self) -> None:
        try:
            self._read_loop()
        except Exception as exc:  # a bug, not the port: FAULT (never reported as a lost port)
            msg = (
                f"glove link on {self._port}: internal error {type(exc).__name__}: {exc}. "
                "Please report it (run with -v for the traceback)"
            )
            log.error("%s", msg)
            log.debug("glove link reader traceback", exc_info=True)
            self._fault(DeviceError(msg))
            with self._cv:
                self._cv.notify_all()

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if not self._try_reopen():
                    self._stop.wait(self.config.reconnect_interval_s)
                continue
            try:
                n = ser.in_waiting
                data = ser.read(n if n > 0 else 1)
            except _TRANSPORT_ERRORS as exc:  # only the port's errors: a bug elsewhere must not look like a lost port
                if self._stop.is_set():
                    break
                # stale, then LOST (with its message), then the port goes: whoever sees the port gone or the
                # link LOST also sees it stale, and a command that finds no port says why
                self._connected.clear()
                self._lost(exc)
                self._drop_port()
                with self._cv:
                    self._cv.notify_all()  # commands waiting for a reply fail now, not at their timeout
                if not self.config.reconnect:
                    self._fatal = DeviceError(self.health.snapshot().message)
                    break
                continue
            now = time.monotonic()
            if data:
                self._on_bytes(data, now)
            self._check_stale(now)

    def _drop_port(self) -> None:
        self._connected.clear()
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except _TRANSPORT_ERRORS:
                pass

    def _try_reopen(self) -> bool:
        try:
            self._open()
        except DeviceBusy as exc:
            # someone else took the path meanwhile: say who, keep trying
            if self.health.state is not LinkState.FAULT:
                self.health.lost(str(exc))
            return False
        except DeviceNotFound:
            return False
        with self._slock:
            self._stats.reconnects += 1
        self._seq_unwrapped = None
        log.info("glove port %s reopened", self._port)
        self._mark_ok()
        if self.config.handshake:
            threading.Thread(target=self._rehandshake, name="glove-rehandshake", daemon=True).start()
        return True

    def _rehandshake(self) -> None:
        try:
            self.handshake()
        except ProtocolVersionError as exc:
            self._fault(exc)
        except DeviceError as exc:
            log.warning("glove handshake after reconnect failed: %s", exc)

    def _on_bytes(self, data: bytes, now: float) -> None:
        with self._slock:
            self._stats.rx_bytes += len(data)
            decoded = self._decoder.feed(data)
            version_error = self._decoder.last_version_error
        if version_error and self._fatal is None:
            self._fault(self._version_error(version_error))
        last_state = max((k for k, d in enumerate(decoded) if d.msg.name == "STATE"), default=-1)
        for k, d in enumerate(decoded):
            self._on_frame(d, now, superseded=k < last_state)

    def _on_frame(self, d: codec.Decoded, now: float, superseded: bool = False) -> None:
        st = self._stats
        name = d.msg.name
        with self._slock:
            st.frames += 1
            # All device->host frames share one sequence counter, so any lost frame shows as a gap.
            if self._seq_unwrapped is None:
                seq = d.seq
            else:
                seq = codec.unwrap_ticks(self._seq_unwrapped, d.seq, 1 << 16)
                missing = seq - self._seq_unwrapped - 1
                if missing > 0:
                    st.gaps += 1
                    st.missing_frames += missing
            self._seq_unwrapped = seq
            if name == "STATE":
                raw_t = d.values[_IDX["t_us"]]
                self._t_unwrapped = codec.unwrap_ticks(self._t_unwrapped, raw_t)
                t_dev = self._t_unwrapped / 1e6
                st.states += 1
                st.arrivals.append(now)
                st.offsets.append(now - t_dev)
            elif name == "LOG":
                st.logs += 1
        if name == "STATE":
            state = state_from_decoded(d, seq, t_dev, now, superseded)
            with self._cv:
                self._latest = state
                self._cv.notify_all()
            if self.health.state is LinkState.STALE:
                self._mark_ok()
            for fn in list(self._listeners):
                try:
                    fn(state)
                except Exception:  # a listener's bug must not stop the glove stream
                    log.exception("glove listener %r failed", fn)
            return
        if name == "LOG":
            (level,) = d.values
            self._logs.append((now, level, d.text))
            log.log(level if level in (10, 20, 30, 40, 50) else 20, "glove: %s", d.text)
            return
        with self._cv:
            if name == "VERSION":
                key = ("VERSION", d.values[0])
            elif name in ("ACK", "CONFIG_VALUE"):
                key = (name, d.as_dict()["cmd_seq"])
            elif name == "STATUS":
                key = None
                if self._status_wanted and d.as_dict()["reason"] == codec.StatusReason.REQUEST:
                    self._status = d
                elif d.as_dict()["reason"] == codec.StatusReason.RESTART:
                    log.warning("glove on %s: its loop restarted after a crash (see its LOG lines)", self._port)
            else:
                key = None
            if key is not None:
                if key in self._pending:
                    self._replies[key] = d
                else:
                    with self._slock:
                        st.late_replies += 1  # nobody waits for it (anymore): dropped, not kept
            self._cv.notify_all()

    # -- public reading API ---------------------------------------------------
    def _check_fatal(self) -> None:
        if self._fatal is not None:
            raise self._fatal

    def latest(self) -> GloveState | None:
        self._check_fatal()
        return self._latest

    def wait_state(self, timeout_s: float) -> GloveState | None:
        """Wait for a STATE newer than the current one."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            start = self._latest.seq if self._latest else None
            while True:
                self._check_fatal()
                cur = self._latest
                if cur is not None and (start is None or cur.seq != start):
                    return cur
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)

    def add_listener(self, fn: Callable[[GloveState], None]) -> None:
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[GloveState], None]) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def is_stale(self, now_s: float | None = None, max_age_s: float | None = None) -> bool:
        s = self._latest
        if s is None or not self._connected.is_set():
            return True
        now = time.monotonic() if now_s is None else now_s
        return now - s.t_host_s > (self.config.stale_after_s if max_age_s is None else max_age_s)

    def logs(self) -> list[tuple[float, int, str]]:
        return list(self._logs)

    def arrival_offsets(self) -> list[float]:
        """Host arrival time minus device time of the recent STATE frames (s), oldest first."""
        with self._slock:
            return list(self._stats.offsets)

    @property
    def stats(self) -> dict:
        now = time.monotonic()
        with self._slock:  # one consistent copy; the reader thread waits for at most these copies
            st = self._stats
            arrivals = tuple(st.arrivals)
            offsets = tuple(st.offsets)
            err = dict(self._decoder.errors)
            counts = {
                "frames": st.frames,
                "states": st.states,
                "drops": self._decoder.dropped,
                "gaps": st.gaps,
                "missing_frames": st.missing_frames,
                "reconnects": st.reconnects,
                "rx_bytes": st.rx_bytes,
                "skipped_bytes": self._decoder.skipped_bytes,
                "logs": st.logs,
                "late_replies": st.late_replies,
            }
        with self._cv:
            pending = len(self._pending)
        recent = [t for t in arrivals if now - t <= 1.0]
        rate = 0.0
        if len(recent) >= 2:
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if recent[-1] > recent[0] else 0.0
        best = min(offsets) if offsets else 0.0  # once: per element it made stats() quadratic (30 % of a core)
        lat = sorted(o - best for o in offsets) if offsets else []
        health = self.health.snapshot()
        return {
            "port": self._port,
            "connected": self._connected.is_set(),
            **counts,
            "rate_hz": round(rate, 2),
            "crc_errors": err["crc"],
            "decode_errors": err,
            "pending_replies": pending,
            # Arrival latency above the best observed (host and glove clocks are not synchronised).
            "latency_ms_p50": round(1e3 * lat[len(lat) // 2], 3) if lat else None,
            "latency_ms_p99": round(1e3 * lat[min(len(lat) - 1, int(len(lat) * 0.99))], 3) if lat else None,
            "stale": self.is_stale(now),
            "health": health.state.value,
            "health_message": health.message,
        }

    # -- commands -------------------------------------------------------------
    def _write(self, name: str, seq: int, values: dict | None, text: str) -> None:
        ser = self._ser
        if ser is None:
            snap = self.health.snapshot()
            raise DeviceError(snap.message or f"glove on {self._port} is not connected")
        data = codec.encode_command(name, seq, values, text)
        try:
            ser.write(data)
        except _TRANSPORT_ERRORS as exc:
            raise DeviceError(
                f"write to the glove on {self._port} failed ({exc}); check the USB cable and that the glove is powered"
            ) from exc

    def _next_seq(self) -> int:
        seq = self._tx_seq
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        return seq

    def _send(self, name: str, values: dict | None = None, text: str = "") -> int:
        with self._wlock:
            seq = self._next_seq()
            self._write(name, seq, values, text)
        return seq

    def _request(
        self,
        name: str,
        reply: str,
        values: dict | None,
        text: str,
        timeout_s: float,
        what: str,
        token: int | None = None,
    ) -> codec.Decoded:
        """Send one command and wait for the reply that answers it (matched by seq, or PING's token)."""
        with self._wlock:
            seq = self._next_seq()
            key = (reply, seq if token is None else token)
            with self._cv:
                if len(self._pending) >= MAX_PENDING:
                    raise DeviceError(f"glove on {self._port}: {MAX_PENDING} commands already wait for replies")
                self._pending.add(key)  # before the write: a quick reply must find its waiter
            try:
                self._write(name, seq, values, text)
            except BaseException:
                with self._cv:
                    self._pending.discard(key)
                raise
        try:
            return self._wait_reply(key, timeout_s, what)
        finally:
            with self._cv:
                self._pending.discard(key)
                self._replies.pop(key, None)

    def _wait_reply(self, key: tuple[str, int], timeout_s: float, what: str) -> codec.Decoded:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while key not in self._replies:
                self._check_fatal()
                if self.health.state in (LinkState.LOST, LinkState.CLOSED):
                    snap = self.health.snapshot()
                    raise DeviceError(snap.message or f"glove on {self._port} is closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError(
                        f"glove on {self._port} did not answer {what} within {timeout_s:.1f} s. Is the "
                        f"Glovity firmware running? (make deploy PORT={self._port})"
                    )
                self._cv.wait(left)
            return self._replies.pop(key)

    def send_haptics(self, duty: Sequence[float]) -> None:
        """ERM duties 0..1 (thumb, index, middle, ring, little); clamped."""
        if len(duty) != len(ERMS):
            raise ValueError("send_haptics takes 5 duties: thumb, index, middle, ring, little")
        vals = {}
        for name, d in zip(ERMS, duty):
            d = 0.0 if d != d else min(1.0, max(0.0, float(d)))  # NaN -> off
            vals[name] = int(round(d * 255))
        self._send("HAPTICS", vals)

    def _version_error(self, detail: str) -> ProtocolVersionError:
        return ProtocolVersionError(
            f"glove on {self._port}: {detail}. The glove firmware and this host use different major "
            f"versions of the glove protocol (host speaks {codec.PROTO_MAJOR}.{codec.PROTO_MINOR}). "
            f"Re-deploy the firmware from this checkout: make deploy PORT={self._port}"
        )

    def handshake(self, timeout_s: float | None = None) -> GloveInfo:
        timeout_s = timeout_s or self.config.handshake_timeout_s
        deadline = time.monotonic() + timeout_s
        token = int(time.monotonic() * 1000) & 0xFFFF
        while True:
            self._check_fatal()
            try:
                left = min(0.25, max(0.01, deadline - time.monotonic()))
                d = self._request("PING", "VERSION", {"token": token}, "", left, "PING", token=token)
                break
            except ProtocolVersionError:
                raise
            except DeviceError:
                if time.monotonic() >= deadline or self._stop.is_set():
                    if self.health.state is LinkState.LOST:
                        raise DeviceError(self.health.snapshot().message) from None
                    raise DeviceError(
                        f"no version reply from the glove on {self._port} within {timeout_s:.1f} s: "
                        f"is the Glovity firmware deployed and running? Run `make deploy PORT={self._port}`, "
                        f"or check `glovity glove monitor --port {self._port}`"
                    ) from None
                if self._ser is None:  # lost while waiting: give the reader time to reopen
                    time.sleep(min(0.05, self.config.reconnect_interval_s))
        v = d.as_dict()
        if v["proto_major"] != codec.PROTO_MAJOR:
            self._fault(self._version_error(f"glove speaks protocol {v['proto_major']}.{v['proto_minor']}"))
            raise self._fatal
        self._info = GloveInfo(
            self._port or "",
            v["glove_id"],
            (v["proto_major"], v["proto_minor"]),
            (v["fw_major"], v["fw_minor"], v["fw_patch"]),
        )
        log.info(
            "glove %s on %s: protocol %d.%d, firmware %d.%d.%d",
            self._info.glove_id,
            self._port,
            *self._info.proto,
            *self._info.firmware,
        )
        return self._info

    def _command(
        self, name: str, reply: str, values: dict | None = None, text: str = "", timeout_s: float | None = None
    ) -> codec.Decoded:
        d = self._request(name, reply, values, text, timeout_s or self.config.command_timeout_s, name)
        res = d.as_dict()["result"]
        if res != codec.Result.OK:
            detail = f": {d.text}" if d.text else ""
            raise CommandError(
                f"glove on {self._port} refused {name}{' ' + text if text else ''}: {RESULTS.get(res, res)}{detail}",
                res,
            )
        return d

    def config_get(self, key: str):
        import json

        d = self._command("CONFIG_GET", "CONFIG_VALUE", text=key)
        k, _, val = d.text.partition("=")
        return json.loads(val)

    def config_set(self, key: str, value) -> object:
        import json

        d = self._command("CONFIG_SET", "CONFIG_VALUE", text=f"{key}={json.dumps(value, separators=(',', ':'))}")
        return json.loads(d.text.partition("=")[2])

    def config_save(self) -> None:
        self._command("CONFIG_SAVE", "ACK")

    def zero(self) -> None:
        self._command("ZERO", "ACK")

    def calibrate_hall(self, step: int, timeout_s: float = 3.0) -> int:
        """1 capture open, 2 capture pinched, 3 derive and apply thresholds; returns the ACK value (uV)."""
        return self._command("CALIBRATE", "ACK", {"step": int(step)}, timeout_s=timeout_s).as_dict()["value"]

    def selftest(self, timeout_s: float = 2.0) -> dict:
        """Run the glove's self-test; the STATUS report in units (waits for the reply to this request)."""
        with self._cv:
            self._status = None
            self._status_wanted = True
        try:
            self._send("SELFTEST")
            deadline = time.monotonic() + timeout_s
            with self._cv:
                while self._status is None:
                    self._check_fatal()
                    if self.health.state in (LinkState.LOST, LinkState.CLOSED):
                        raise DeviceError(self.health.snapshot().message or f"glove on {self._port} is closed")
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise DeviceError(f"glove on {self._port} sent no self-test report within {timeout_s} s")
                    self._cv.wait(min(left, 0.05))
                return codec.physical(self._status)
        finally:
            with self._cv:
                self._status_wanted = False

    def repl(self) -> None:
        """Ask the firmware to stop streaming and give the REPL back."""
        self._command("REPL", "ACK", {"magic": codec.CONSTANTS["REPL_MAGIC"]})
