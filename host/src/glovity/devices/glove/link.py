"""GloveLink: the host's end of the glove protocol.

Opens the glove's USB CDC port through ``serial.serial_for_url`` (so real
ports, pseudo-terminals, ``loop://`` and ``socket://`` all work), reads on its
own thread, resynchronises after garbage (REPL banners, tracebacks), drops and
counts corrupt frames, counts sequence gaps, unwraps the device clock,
handshakes the protocol version, and reconnects when the port vanishes.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Sequence

import serial

from glovity.devices import usb
from glovity.errors import DeviceError, DeviceNotFound, ProtocolVersionError
from glovity.protocol import codec

log = logging.getLogger(__name__)

FINGERS = ("index", "middle", "ring", "little")
IMUS = ("hand", "thumb", "index", "middle", "ring", "little")
ERMS = ("thumb", "index", "middle", "ring", "little")
RESULTS = {0: "ok", 1: "bad argument", 2: "unknown key", 3: "failed", 4: "busy", 5: "unknown command"}

_STATE = codec.MESSAGES["STATE"]
_IDX = {n: i for i, n in enumerate(_STATE.field_names)}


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
    baud: int = 115200  # ignored by USB CDC, used by serial adapters
    handshake: bool = True  # PING/VERSION before streaming is trusted
    handshake_timeout_s: float = 2.0
    reconnect: bool = True
    reconnect_interval_s: float = 0.5
    stale_after_s: float = 0.1  # no STATE for this long = stale
    command_timeout_s: float = 1.0

    def validate(self) -> None:
        from glovity.errors import ConfigError

        for name in ("handshake_timeout_s", "reconnect_interval_s", "stale_after_s", "command_timeout_s"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0")


class CommandError(DeviceError):
    pass


@dataclass
class _Stats:
    frames: int = 0
    states: int = 0
    gaps: int = 0
    missing_frames: int = 0
    reconnects: int = 0
    rx_bytes: int = 0
    logs: int = 0
    arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4000))
    offsets: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))


def state_from_decoded(d: codec.Decoded, seq: int, t_device_s: float, t_host_s: float) -> GloveState:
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
        imu_ok=tuple(bool(v[i["imu_ok"]] >> k & 1) for k in range(6)),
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
    )


class GloveLink:
    """Host end of the glove link. No I/O until connect()."""

    def __init__(self, config: GloveLinkConfig | None = None):
        self.config = config or GloveLinkConfig()
        self._ser: serial.SerialBase | None = None
        self._port: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wlock = threading.Lock()
        self._cv = threading.Condition()
        self._decoder = codec.StreamDecoder()
        self._latest: GloveState | None = None
        self._listeners: list[Callable[[GloveState], None]] = []
        self._replies: dict[tuple[str, int], codec.Decoded] = {}
        self._status: codec.Decoded | None = None
        self._logs: collections.deque = collections.deque(maxlen=200)
        self._tx_seq = 0
        self._seq_unwrapped: int | None = None
        self._t_unwrapped: int | None = None
        self._stats = _Stats()
        self._info: GloveInfo | None = None
        self._fatal: BaseException | None = None
        self._connected = threading.Event()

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
        self._port = self.config.port or usb.find_port(
            usb.GLOVE, "glove", "Is the glove flashed with MicroPython (make flash) and plugged in?"
        )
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

    def _open(self) -> None:
        try:
            ser = serial.serial_for_url(self._port, baudrate=self.config.baud, timeout=0.02, do_not_open=True)
            ser.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceNotFound(
                f"cannot open the glove port {self._port}: {exc}. Check the cable, that no other program "
                f"(mpremote, a serial monitor) holds the port, and your permissions (dialout group)"
            ) from exc
        self._ser = ser
        self._decoder = codec.StreamDecoder()
        self._connected.set()

    def close(self) -> None:
        """Stop the reader and close the port (the glove's own watchdog stops the ERMs)."""
        if self._ser is not None and self._connected.is_set():
            try:
                self.send_haptics((0, 0, 0, 0, 0))
            except Exception:  # closing must not fail because the port already died
                pass
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser = None
        self._connected.clear()

    def __enter__(self) -> GloveLink:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading ------------------------------------------------------------
    def _reader(self) -> None:
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if not self._try_reopen():
                    self._stop.wait(self.config.reconnect_interval_s)
                continue
            try:
                n = ser.in_waiting
                data = ser.read(n if n > 0 else 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if self._stop.is_set():
                    break
                log.warning(
                    "glove port %s lost (%s)%s", self._port, exc, "; reconnecting" if self.config.reconnect else ""
                )
                self._drop_port()
                if not self.config.reconnect:
                    self._fatal = DeviceError(f"glove port {self._port} lost: {exc}")
                    break
                continue
            if data:
                self._on_bytes(data, time.monotonic())

    def _drop_port(self) -> None:
        self._connected.clear()
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass

    def _try_reopen(self) -> bool:
        try:
            self._open()
        except DeviceNotFound:
            return False
        self._stats.reconnects += 1
        self._seq_unwrapped = None
        log.info("glove port %s reopened", self._port)
        if self.config.handshake:
            threading.Thread(target=self._rehandshake, daemon=True).start()
        return True

    def _rehandshake(self) -> None:
        try:
            self.handshake()
        except ProtocolVersionError as exc:
            self._fatal = exc
        except DeviceError as exc:
            log.warning("glove handshake after reconnect failed: %s", exc)

    def _on_bytes(self, data: bytes, now: float) -> None:
        st = self._stats
        st.rx_bytes += len(data)
        decoded = self._decoder.feed(data)
        if self._decoder.last_version_error and self._fatal is None:
            self._fatal = self._version_error(self._decoder.last_version_error)
        for d in decoded:
            self._on_frame(d, now)

    def _on_frame(self, d: codec.Decoded, now: float) -> None:
        st = self._stats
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
        name = d.msg.name
        if name == "STATE":
            raw_t = d.values[_IDX["t_us"]]
            self._t_unwrapped = codec.unwrap_ticks(self._t_unwrapped, raw_t)
            t_dev = self._t_unwrapped / 1e6
            state = state_from_decoded(d, seq, t_dev, now)
            st.states += 1
            st.arrivals.append(now)
            st.offsets.append(now - t_dev)
            with self._cv:
                self._latest = state
                self._cv.notify_all()
            for fn in list(self._listeners):
                try:
                    fn(state)
                except Exception:
                    log.exception("glove listener %r failed", fn)
            return
        if name == "LOG":
            st.logs += 1
            (level,) = d.values
            self._logs.append((now, level, d.text))
            log.log(level if level in (10, 20, 30, 40, 50) else 20, "glove: %s", d.text)
            return
        with self._cv:
            if name == "VERSION":
                self._replies[("VERSION", d.values[0])] = d
            elif name in ("ACK", "CONFIG_VALUE"):
                cmd_seq = d.as_dict()["cmd_seq"]
                self._replies[(name, cmd_seq)] = d
            elif name == "STATUS":
                self._status = d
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

    @property
    def stats(self) -> dict:
        st = self._stats
        now = time.monotonic()
        # tuple() copies a deque in one C call, so the reader thread appending
        # meanwhile cannot break the iteration below.
        arrivals = tuple(st.arrivals)
        offsets = tuple(st.offsets)
        recent = [t for t in arrivals if now - t <= 1.0]
        rate = 0.0
        if len(recent) >= 2:
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if recent[-1] > recent[0] else 0.0
        lat = sorted(o - min(offsets) for o in offsets) if offsets else []
        err = dict(self._decoder.errors)
        return {
            "port": self._port,
            "connected": self._connected.is_set(),
            "frames": st.frames,
            "states": st.states,
            "rate_hz": round(rate, 2),
            "drops": self._decoder.dropped,
            "crc_errors": err["crc"],
            "decode_errors": err,
            "gaps": st.gaps,
            "missing_frames": st.missing_frames,
            "reconnects": st.reconnects,
            "rx_bytes": st.rx_bytes,
            "skipped_bytes": self._decoder.skipped_bytes,
            "logs": st.logs,
            # Arrival latency above the best observed (host and glove clocks are not synchronised).
            "latency_ms_p50": round(1e3 * lat[len(lat) // 2], 3) if lat else None,
            "latency_ms_p99": round(1e3 * lat[min(len(lat) - 1, int(len(lat) * 0.99))], 3) if lat else None,
            "stale": self.is_stale(now),
        }

    # -- commands -------------------------------------------------------------
    def _send(self, name: str, values: dict | None = None, text: str = "") -> int:
        ser = self._ser
        if ser is None:
            raise DeviceError(f"glove on {self._port} is not connected")
        with self._wlock:
            seq = self._tx_seq
            self._tx_seq = (self._tx_seq + 1) & 0xFFFF
            data = codec.encode_command(name, seq, values, text)
            try:
                ser.write(data)
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(f"write to glove on {self._port} failed: {exc}") from exc
        return seq

    def _wait_reply(self, key: tuple[str, int], timeout_s: float, what: str) -> codec.Decoded:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while key not in self._replies:
                self._check_fatal()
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
        if len(duty) != 5:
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
            self._send("PING", {"token": token})
            try:
                d = self._wait_reply(("VERSION", token), min(0.25, max(0.01, deadline - time.monotonic())), "PING")
                break
            except DeviceError:
                if time.monotonic() >= deadline:
                    raise DeviceError(
                        f"no version reply from the glove on {self._port} within {timeout_s:.1f} s: "
                        f"is the Glovity firmware deployed and running? Run `make deploy PORT={self._port}`, "
                        f"or check `glovity glove monitor --port {self._port}`"
                    ) from None
        v = d.as_dict()
        if v["proto_major"] != codec.PROTO_MAJOR:
            self._fatal = self._version_error(f"glove speaks protocol {v['proto_major']}.{v['proto_minor']}")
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
        seq = self._send(name, values, text)
        d = self._wait_reply((reply, seq), timeout_s or self.config.command_timeout_s, name)
        res = d.as_dict()["result"]
        if res != 0:
            raise CommandError(
                f"glove on {self._port} refused {name}{' ' + text if text else ''}: {RESULTS.get(res, res)}"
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
        return self._command("CALIBRATE", "ACK", {"step": step}, timeout_s=timeout_s).as_dict()["value"]

    def selftest(self, timeout_s: float = 2.0) -> dict:
        with self._cv:
            self._status = None
        self._send("SELFTEST")
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._status is None:
                if time.monotonic() >= deadline:
                    raise DeviceError(f"glove on {self._port} sent no self-test report within {timeout_s} s")
                self._cv.wait(0.05)
            return codec.physical(self._status)

    def repl(self) -> None:
        """Ask the firmware to stop streaming and give the REPL back."""
        self._command("REPL", "ACK", {"magic": codec.CONSTANTS["REPL_MAGIC"]})
