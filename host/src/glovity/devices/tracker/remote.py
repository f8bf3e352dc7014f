"""A remote tracker: wrist poses from another process over a local Unix socket (the world twin's
tracker channel), read like a Vive Tracker through SteamVR.

    src = RemoteTracker(RemoteTrackerConfig(path=info["channels"]["tracker"]))
    src.connect()              # starts the reader; the socket may appear later (reconnects)
    s = src.latest()           # PoseSample stamped on arrival with this host's monotonic clock
    s.clutch                   # the operator's clutch (True: follow) carried with each pose
    src.is_stale()             # no valid pose for stale_after_s: the arm path holds

Wire format (one JSON object per line, glovity/world/channels.py):
`{"seq", "t_s", "p": [x, y, z], "q": [w, x, y, z], "valid", "clutch"}`. A line that does not parse,
or lacks a field, is dropped and counted (`bad_lines`), never published. When the socket closes or
cannot be opened, the source retries every `reconnect_s`; meanwhile nothing is published, so it goes
stale after `stale_after_s` like a tracker whose base stations went dark.
"""

from __future__ import annotations

import json
import logging
import socket
import time
from dataclasses import dataclass

from glovity.config import bounded, check_fields
from glovity.devices.tracker.common import PoseSourceBase
from glovity.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass
class RemoteTrackerConfig:
    path: str = ""  # the Unix socket of the tracker channel (the world twin's start-up line, channels.tracker)
    stale_after_s: float = bounded(0.1, 0.005, 2.0, "s")
    reconnect_s: float = bounded(0.2, 0.01, 10.0, "s")
    name: str = "remote tracker (world twin)"

    def validate(self) -> None:
        check_fields(self, "tracker")
        if not self.path:
            raise ConfigError("tracker.path: the tracker channel's socket path is required (see `glovity twin world`)")


class RemoteTracker(PoseSourceBase):
    def __init__(self, config: RemoteTrackerConfig) -> None:
        config.validate()
        super().__init__(rate_hz=1000.0, stale_after_s=config.stale_after_s)
        self.config = config
        self.name = config.name
        self.bad_lines = 0
        self.connects = 0
        self.last_source_t_s: float | None = None  # the sender's t_s of the newest sample
        self.latency_s: float | None = None  # arrival - sender's t_s (one machine, one monotonic clock)
        self._sock: socket.socket | None = None

    def _open_socket(self) -> socket.socket | None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(0.1)
        try:
            s.connect(self.config.path)
        except OSError:
            s.close()
            return None
        self.connects += 1
        return s

    def _run(self) -> None:
        buf = b""
        try:
            while not self._stop.is_set():
                if self._sock is None:
                    self._sock = self._open_socket()
                    buf = b""
                    if self._sock is None:
                        self._stop.wait(self.config.reconnect_s)
                        continue
                try:
                    chunk = self._sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    chunk = b""
                if not chunk:
                    log.warning("%s: %s closed; reconnecting", self.name, self.config.path)
                    self._sock.close()
                    self._sock = None
                    continue
                buf += chunk
                if b"\n" not in buf:
                    if len(buf) > 65536:
                        self.bad_lines += 1
                        buf = b""
                    continue
                *lines, buf = buf.split(b"\n")
                now = time.monotonic()
                for line in lines:
                    self._line(line, now)
        except BaseException as exc:  # surfaced through .error and staleness
            self.error = exc
            log.exception("%s: reader failed", self.name)
        finally:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def _line(self, line: bytes, now: float) -> None:
        try:
            m = json.loads(line)
            p, q, valid = m["p"], m["q"], bool(m["valid"])
            clutch = bool(m.get("clutch", False))
            t_src = float(m["t_s"])
            if len(p) != 3 or len(q) != 4:
                raise ValueError("p needs 3 values and q 4")
        except (ValueError, KeyError, TypeError):
            self.bad_lines += 1
            return
        self.last_source_t_s = t_src
        self.latency_s = now - t_src
        self.publish(p, q, valid, now, clutch)
