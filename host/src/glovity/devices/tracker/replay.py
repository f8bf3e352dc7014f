"""Recorded pose streams: the file format, a writer, and a source that replays one.

File format ("glovity pose stream", JSON Lines, UTF-8, one object per line):

    {"format": "glovity-pose-stream", "version": 1, "frame": "openvr", "source": "Vive Tracker LHR-1A2B3C4D"}
    {"t_s": 0.0, "p": [0.112, 1.204, -0.331], "q": [0.998, 0.01, -0.05, 0.002], "valid": true}
    {"t_s": 0.004, "p": [...], "q": [...], "valid": true}

- line 1, the header: `format` and `version` (this reader takes version 1), `frame` (the space the
  poses are in: "openvr" = +Y up as SteamVR gives them, "zup" = after frames.openvr_to_zup, or any
  name the writer chose), `source` (free text), optional `created_unix_s`.
- then one sample per line: `t_s` seconds since the stream's first sample (non-decreasing),
  `p` position in metres, `q` unit quaternion (w, x, y, z), `valid` false while tracking was lost.
Blank lines are ignored; anything else that does not parse is an error naming the line.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glovity.devices.tracker.base import PoseSample
from glovity.devices.tracker.common import PoseSourceBase
from glovity.errors import ConfigError

FORMAT = "glovity-pose-stream"
VERSION = 1


@dataclass(frozen=True)
class PoseStream:
    header: dict
    t_s: np.ndarray  # (N,)
    position_m: np.ndarray  # (N, 3)
    quat_wxyz: np.ndarray  # (N, 4)
    valid: np.ndarray  # (N,) bool


def read_pose_stream(path) -> PoseStream:
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise ConfigError(f"pose stream {p}: cannot read ({exc.strerror})") from exc
    rows = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]
    if not rows:
        raise ConfigError(f"pose stream {p}: empty file")
    try:
        header = json.loads(rows[0][1])
    except ValueError as exc:
        raise ConfigError(f"pose stream {p}:1: header is not JSON ({exc})") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ConfigError(f"pose stream {p}:1: not a {FORMAT} file (header {rows[0][1][:80]!r})")
    if header.get("version") != VERSION:
        raise ConfigError(
            f"pose stream {p}:1: version {header.get('version')!r} is not supported (this reads {VERSION})"
        )
    ts, ps, qs, vs = [], [], [], []
    last_t = -np.inf
    for n, ln in rows[1:]:
        try:
            d = json.loads(ln)
            t = float(d["t_s"])
            pos = [float(v) for v in d["p"]]
            q = [float(v) for v in d["q"]]
            valid = bool(d.get("valid", True))
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"pose stream {p}:{n}: bad sample ({exc}); expected t_s, p[3], q[4], valid") from exc
        if len(pos) != 3 or len(q) != 4:
            raise ConfigError(f"pose stream {p}:{n}: p needs 3 numbers and q 4 (w, x, y, z)")
        if t < last_t:
            raise ConfigError(f"pose stream {p}:{n}: t_s goes backwards ({t} after {last_t})")
        last_t = t
        ts.append(t)
        ps.append(pos)
        qs.append(q)
        vs.append(valid)
    if not ts:
        raise ConfigError(f"pose stream {p}: header only, no samples")
    return PoseStream(header, np.array(ts), np.array(ps), np.array(qs), np.array(vs, dtype=bool))


class PoseStreamWriter:
    """Write samples (e.g. as a PoseSource listener) to a pose stream file."""

    def __init__(self, path, frame: str, source: str) -> None:
        self.path = Path(path)
        self.frame = frame
        self.source = source
        self._f = None
        self._t0: float | None = None
        self.samples = 0

    def open(self) -> PoseStreamWriter:
        self._f = self.path.open("w", encoding="utf-8")
        header = {"format": FORMAT, "version": VERSION, "frame": self.frame, "source": self.source}
        header["created_unix_s"] = time.time()
        self._f.write(json.dumps(header) + "\n")
        return self

    def __call__(self, s: PoseSample) -> None:
        self.write(s)

    def write(self, s: PoseSample) -> None:
        if self._t0 is None:
            self._t0 = s.t_s
        rec = {
            "t_s": round(s.t_s - self._t0, 6),
            "p": [round(float(v), 6) for v in s.position_m],
            "q": [round(float(v), 7) for v in s.quat_wxyz],
            "valid": bool(s.valid),
        }
        self._f.write(json.dumps(rec) + "\n")
        self.samples += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> PoseStreamWriter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


class ReplaySource(PoseSourceBase):
    """Publishes a recorded stream with its original timing (x speed), stamped on this host's clock."""

    def __init__(self, path, speed: float = 1.0, loop: bool = False, stale_after_s: float = 0.1) -> None:
        if not 0.01 <= speed <= 100.0:
            raise ConfigError(f"tracker.speed: must be 0.01..100, got {speed}")
        super().__init__(rate_hz=1000.0, stale_after_s=stale_after_s)
        self.path = Path(path)
        self.speed = speed
        self.loop = loop
        self.name = f"replay {self.path.name}"
        self.stream: PoseStream | None = None
        self.finished = False
        self._i = 0
        self._t0 = 0.0

    def _open(self) -> None:
        self.stream = read_pose_stream(self.path)
        self._i = 0
        self._t0 = time.monotonic()
        self.finished = False

    def _poll(self):
        s = self.stream
        now = time.monotonic()
        elapsed = (now - self._t0) * self.speed + s.t_s[0]
        if self._i >= len(s.t_s):
            if not self.loop:
                self.finished = True
                return None
            self._i = 0
            self._t0 = now
            elapsed = s.t_s[0]
        if s.t_s[self._i] > elapsed:
            return None
        # publish the newest due sample (at 1 kHz polling nothing is skipped below 1 kHz streams)
        j = self._i
        while j + 1 < len(s.t_s) and s.t_s[j + 1] <= elapsed:
            j += 1
        self._i = j + 1
        return s.position_m[j], s.quat_wxyz[j], bool(s.valid[j]), None
