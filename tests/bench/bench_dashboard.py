"""What the teleop dashboard costs: its own CPU, and what it does to a control path's wake-up latency.

The dashboard (rich, updating in place) draws into a real terminal (a pseudo-terminal whose other end a
thread drains) from a status dict with every section the runtime's has (and the recorder's), on its own thread. Beside it a stand-in control
path: a producer thread sets an event every 10 ms (a device frame arriving) and the path thread wakes,
does ~0.2 ms of Python work (a path step) and notes how long the wake-up took. Phases alternate in one
run (no view, dashboard at 4 Hz, no view, dashboard at 10 Hz, plain log at 4 Hz), so the comparison
is within one load.

Prints: the view thread's CPU share of one core (time.thread_time of the view thread over the phase's
wall time) and per frame, the whole process's CPU share, and the path's wake-up p50/p99 with and
without the view. Targets: the dashboard at 4 Hz under 2 % of a core, at 10 Hz under 5 %, a frame's
CPU p99 under 10 ms, and the path's p99 wake-up with the dashboard at most 1 ms above the run without.

    .venv/bin/python tests/bench/bench_dashboard.py [--phase-s 5]
"""

from __future__ import annotations

import argparse
import copy
import os
import pty
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from targets import Report  # noqa: E402

from glovity.view.live import LiveView  # noqa: E402
from glovity.view.status import SCHEMA  # noqa: E402

STATUS = {
    "schema": SCHEMA,
    "t_s": 0.0,
    "rig": {"config": "configs/sim.toml"},
    "paths": {
        n: {"rate_hz": 100.0, "input_hz": 100.0, "latency_p50_ms": 0.2, "latency_p99_ms": 0.8, "safe": False}
        for n in ("hand", "haptics", "wrench", "arm")
    },
    "devices": {
        n: {"device": n, "port": f"/dev/pts/{i}", "state": "ok", "message": "", "losses": 0, "recoveries": 0}
        for i, n in enumerate(("glove", "hand", "ft300", "forearm", "arm", "tracker"))
    },
    "wrench": {"raw": [1.0, 2.0, 3.0, 0.1, 0.2, 0.3], "compensated": [0.5, 1.0, 1.5, 0.0, 0.1, 0.1]},
    "servos": {"command_deg": [180.0, 181.0, 182.0, 183.0], "present_deg": [180.0, 181.0, 182.0, 183.0]},
    "glove": {
        "bend_deg": {"index": 10.0, "middle": 20.0, "ring": 30.0, "little": 40.0},
        "thumb_bend_deg": 5.0,
        "thumb_rot_deg": 3.0,
        "pinch": 0.3,
        "erm_applied": [0.0, 0.4, 0.2, 0.0, 0.0],
    },
    "hand": {"command": [900] * 6, "angles": [880] * 6, "forces_g": [0, 0, 0, 120, 90, 0]},
    "erm_duty": [0.0, 0.4, 0.2, 0.0, 0.0],
    "arm": {
        "clutch": "engaged",
        "state": "engaged",
        "path_reason": None,
        "driver_state": "servoing",
        "q_rad": [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
        "tcp_pose": [-0.5, -0.3, 0.3, 2.77, 0.0, 0.0],
        "force_stop": False,
    },
    "tracker": {"source": "twin", "position_m": [0.9, 0.8, -0.2], "valid": True, "clutch": True, "latency_ms": 0.2},
    "task": {
        "name": "page-flip",
        "phase": "press",
        "success": None,
        "operator": {"task": "page-flip", "running": True, "phase": "slide"},
        "results": [],
    },
    "twin": {"kind": "world", "alive": True, "physics": {"real_time_factor": 1.0}},
    # the recorder's section (branch recint), so a frame costs what it will with `glovity record`
    "record": {
        "state": "recording",
        "episode": 4,
        "saved": 3,
        "discarded": 0,
        "elapsed_s": 2.0,
        "target_s": 20.0,
        "streams": ["glove", "hand_cmd", "ft", "forearm_cmd", "arm", "cam0"],
        "last_flags": ["short"],
        "out": "data/run",
    },
    "faults": [],
}


class Status:
    """The runtime's status(): a fresh dict each call, values changing as they do in a run."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def __call__(self) -> dict:
        st = copy.deepcopy(STATUS)
        t = time.monotonic() - self.t0
        st["t_s"] = t
        st["wrench"]["compensated"][2] = 3.0 * np.sin(t)
        st["glove"]["pinch"] = 0.5 + 0.5 * np.sin(t)
        st["record"]["elapsed_s"] = t % 20.0
        return st


class ControlPath:
    """A producer 'device' at 100 Hz and an event-driven path thread that measures its wake-up latency."""

    def __init__(self, period_s: float = 0.01, work_s: float = 0.0002) -> None:
        self.period_s, self.work_s = period_s, work_s
        self.ev = threading.Event()
        self.t_set = 0.0
        self.lat: list[float] = []
        self.stop = threading.Event()

    def _producer(self) -> None:
        nxt = time.monotonic()
        while not self.stop.is_set():
            nxt += self.period_s
            time.sleep(max(0.0, nxt - time.monotonic()))
            self.t_set = time.monotonic()
            self.ev.set()

    def _path(self) -> None:
        while not self.stop.is_set():
            if not self.ev.wait(0.1):
                continue
            woke = time.monotonic()
            self.ev.clear()
            self.lat.append(woke - self.t_set)
            end = woke + self.work_s
            x = 0
            while time.monotonic() < end:  # a path step's Python work
                x += 1

    def start(self) -> None:
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._producer, self._path)]
        for t in self.threads:
            t.start()

    def take(self) -> np.ndarray:
        out, self.lat = np.array(self.lat), []
        return out

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(1.0)


def _drain(fd: int, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            if not os.read(fd, 65536):
                return
        except OSError:
            return


def phase(path: ControlPath, duration_s: float, mode: str | None, hz: float, tty) -> dict:
    view = None
    if mode is not None:
        view = LiveView(Status(), print_hz=hz, mode=mode, out=tty)
    path.take()
    c0, w0 = time.process_time(), time.monotonic()
    if view is not None:
        view.start()
    time.sleep(duration_s)
    if view is not None:
        view.stop()
    cpu, wall = time.process_time() - c0, time.monotonic() - w0
    lat = path.take() * 1e3
    out = {
        "process_cpu_pct": 100.0 * cpu / wall,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "n": int(lat.size),
    }
    if view is not None:
        out.update(view.stats())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phase-s", type=float, default=5.0, help="seconds per phase (default 5)")
    args = ap.parse_args(argv)
    master, slave = pty.openpty()
    tty = os.fdopen(slave, "w", buffering=1)
    os.environ.setdefault("COLUMNS", "120")
    os.environ.setdefault("LINES", "50")
    stop = threading.Event()
    threading.Thread(target=_drain, args=(master, stop), daemon=True).start()
    # One frame before the phases: the first frame of a run also imports the renderer (once per run,
    # not per frame), which would be the p99 of a 20-frame phase.
    import io

    from rich.console import Console

    from glovity.view.dashboard import render
    from glovity.view.status import teleop_view

    Console(file=io.StringIO(), force_terminal=True, width=120).print(render(teleop_view(Status()())))
    path = ControlPath()
    path.start()
    try:
        runs = [
            ("none", None, 0.0),
            ("tui 4 Hz", "tui", 4.0),
            ("none", None, 0.0),
            ("tui 10 Hz", "tui", 10.0),
            ("none", None, 0.0),
            ("plain 4 Hz", "plain", 4.0),
        ]
        res = [(name, phase(path, args.phase_s, mode, hz, tty)) for name, mode, hz in runs]
    finally:
        path.close()
        stop.set()
        tty.close()
        os.close(master)
    for name, r in res:
        print(
            f"{name:<11} process CPU {r['process_cpu_pct']:5.1f}%  path wake-up p50 {r['p50_ms']:.3f} ms "
            f"p99 {r['p99_ms']:.3f} ms (n={r['n']})"
            + (
                f"  view {r['cpu_share_pct']:.2f}% of a core, {r['frames']} frames, "
                f"{r['frame_cpu_ms_p50']:.2f}/{r['frame_cpu_ms_p99']:.2f} ms per frame p50/p99"
                if "frames" in r
                else ""
            )
        )
    base = [r for n, r in res if n == "none"]
    tui4 = dict(res)["tui 4 Hz"]
    tui10 = dict(res)["tui 10 Hz"]
    plain = dict(res)["plain 4 Hz"]
    base_p99 = float(np.median([r["p99_ms"] for r in base]))
    rep = Report("teleop dashboard (rich, in a pseudo-terminal) beside a 100 Hz event-driven path")
    rep.check("dashboard 4 Hz: view thread CPU", tui4["cpu_share_pct"], "<", 2.0, "% of a core")
    rep.check("dashboard 10 Hz: view thread CPU", tui10["cpu_share_pct"], "<", 5.0, "% of a core")
    rep.check("dashboard frame CPU p99", max(tui4["frame_cpu_ms_p99"], tui10["frame_cpu_ms_p99"]), "<", 10.0, "ms")
    rep.figure("dashboard frame CPU p50", tui4["frame_cpu_ms_p50"], "ms")
    rep.figure("plain log 4 Hz: view thread CPU", plain["cpu_share_pct"], "% of a core")
    rep.figure("process CPU, no view (median)", float(np.median([r["process_cpu_pct"] for r in base])), "%")
    rep.figure("process CPU, dashboard 4 Hz", tui4["process_cpu_pct"], "%")
    rep.figure("path wake-up p99, no view (median of 3)", base_p99, "ms")
    rep.check("path wake-up p99, dashboard 4 Hz, above no view", tui4["p99_ms"] - base_p99, "<=", 1.0, "ms")
    rep.figure("path wake-up p99, dashboard 10 Hz, above no view", tui10["p99_ms"] - base_p99, "ms")
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
