"""The optional 3D view: the scene records of `view/scene.py` sent to Rerun (extra `viz`, rerun-sdk).

    viz = VizView(runtime.status, VizConfig(save_path="run.rrd"), world_fn=world_client_latest)
    viz.start(); ...; viz.stop()

On its own thread, at `rate_hz`: the status (and, on the twin, the newest world-state snapshot) becomes
records (arm and hand from the world's body poses, or from FK of the measured joints on the real rig;
the force as an arrow; the main signals as time series) and goes to a Rerun recording: a viewer it
spawns (`spawn`), an .rrd file (`save_path`), or both. Like the dashboard it never touches a device,
and its CPU time is measured on its own thread (`stats()`).

rerun-sdk is about 190 MB (a viewer binary inside) plus pyarrow: it is not installed by `make test`;
`make test-viz` installs it and reads a recording back.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError, require_package
from glovity.view.scene import Record, fk_records, signal_records, world_records
from glovity.view.status import teleop_view

log = logging.getLogger(__name__)

APP_ID = "glovity_teleop"
TIMELINE = "t"


@dataclass
class VizConfig:
    spawn: bool = False  # start a Rerun viewer and stream to it
    save_path: str | None = None  # write the recording to this .rrd file
    rate_hz: float = bounded(10.0, 0.5, 60.0, "Hz")

    def validate(self) -> None:
        check_fields(self, "viz")
        if not self.spawn and not self.save_path:
            raise ConfigError("viz: nowhere to send the 3D view: spawn a viewer or give save_path (an .rrd file)")
        if self.save_path is not None and not str(self.save_path).endswith(".rrd"):
            raise ConfigError(f"viz.save_path: {self.save_path!r} must end in .rrd (a Rerun recording)")


def rerun():
    return require_package("rerun", "viz", "The 3D view (--viz)")


class RerunSink:
    """One Rerun recording: `send(t_s, records)`, `close()`."""

    def __init__(self, config: VizConfig) -> None:
        config.validate()
        self.config = config
        self._rr = None
        self._rec = None

    def open(self) -> RerunSink:
        rr = rerun()
        self._rr = rr
        rec = rr.RecordingStream(APP_ID)
        if self.config.save_path:
            rec.save(self.config.save_path)
        if self.config.spawn:
            rec.spawn(connect=not self.config.save_path)
            if self.config.save_path:  # both: the file and the viewer
                rec.set_sinks(rr.FileSink(self.config.save_path), rr.GrpcSink())
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._rec = rec
        return self

    def send(self, t_s: float, records: list[Record]) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time(TIMELINE, duration=float(t_s))
        for r in records:
            d = r.data
            if r.kind == "lines":
                rec.log(r.path, rr.LineStrips3D(d["strips"]))
            elif r.kind == "frame":
                w, x, y, z = d["quat_wxyz"]
                rec.log(
                    r.path, rr.Transform3D(translation=d["translation"], quaternion=rr.Quaternion(xyzw=[x, y, z, w]))
                )
            elif r.kind == "arrow":
                rec.log(r.path, rr.Arrows3D(origins=[d["origin"]], vectors=[d["vector"]]))
            elif r.kind == "scalar":
                rec.log(r.path, rr.Scalars(d["value"]))

    def close(self) -> None:
        if self._rec is not None:
            try:
                self._rec.flush()
            finally:
                self._rec.disconnect()
                self._rec = None


class VizView:
    """Status (and world) -> records -> Rerun, on a thread of its own."""

    def __init__(
        self,
        status_fn: Callable[[], dict],
        config: VizConfig,
        world_fn: Callable[[], dict | None] | None = None,
        sink=None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        config.validate()
        self.status_fn = status_fn
        self.world_fn = world_fn
        self.config = config
        self.sink = sink if sink is not None else RerunSink(config)
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0: float | None = None
        self.frames = 0
        self.errors = 0
        self.cpu_s = 0.0
        self._wall_s = 0.0

    def records(self) -> list[Record]:
        """One frame's records: the world's poses when there is a world, else FK of the measured joints."""
        view = teleop_view(self.status_fn())
        world = self.world_fn() if self.world_fn is not None else None
        if world:
            out = world_records(world)
        else:
            arm = view.get("arm") or {}
            out = fk_records(arm.get("q_rad"), (view.get("wrench") or {}).get("compensated"))
        return out + signal_records(view)

    def start(self) -> VizView:
        if self._thread is None:
            self.sink.open()
            self._t0 = self._clock()
            self._thread = threading.Thread(target=self._run, name="viz-view", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        from glovity import priority

        priority.background(0, "viz view")  # a frame can wait; the paths' threads of a realtime rig cannot
        period = 1.0 / self.config.rate_hz
        while not self._stop.wait(period):
            self._frame()
        self._frame()

    def _frame(self) -> None:
        c0 = time.thread_time()
        try:
            self.sink.send(self._clock() - self._t0, self.records())
            self.frames += 1
        except Exception:  # noqa: BLE001 - the 3D view must not end the run
            self.errors += 1
            log.warning("3D view: a frame failed", exc_info=True)
        finally:
            self.cpu_s += time.thread_time() - c0

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._thread = None
        self._wall_s = self._clock() - self._t0
        self.sink.close()

    def stats(self) -> dict:
        wall = self._wall_s or ((self._clock() - self._t0) if self._t0 is not None else 0.0)
        return {
            "frames": self.frames,
            "errors": self.errors,
            "cpu_s": round(self.cpu_s, 4),
            "cpu_share_pct": round(100.0 * self.cpu_s / wall, 2) if wall > 0 else None,
        }
