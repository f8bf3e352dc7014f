"""Benchmark: the teleop runtime on the world twin for 60 s (configs/sim.toml): per path rate, p50/p99
host-side latency (arrival of the input -> the command's bytes written) and the host's CPU use.

The runtime runs in this process, exactly what `glovity teleop` runs (the status taken at 4 Hz, as the
live view does); the world twin (MuJoCo, the UR controller, the FT300, RH56, glove and forearm twins and
the scripted operator) is its own process, so it is excluded from the host's CPU by construction. The
scripted operator flips the page once; the arm is kept engaged (`Runtime.engage_arm()`) for the whole
window so the arm path steps (IK per pose) throughout.

CPU: `time.process_time()` of this process over the window (every host thread: drivers, paths, watchdogs,
the status), against wall time, in % of one core. The UR driver's servo process (ur_rtde at 500 Hz, a
child of the host that exists on the real rig too) is reported beside it from /proc.

Targets (exit 1 on a miss): the glove -> hand path and the FT300 -> forearm path at their device rates
(>= 97 % of the glove's loop rate and of the FT300's 100 Hz) with p99 < 2 ms; the host process under 30 %
of one core.

Priority: the shipped sim.toml asks `[rig] priority = "realtime"` (and the twin realtime); `--host-priority
normal` measures without it. The figures depend on how fast the shared machine is at the moment: the
"machine: reference Python loop" rows time a fixed loop before and after the window, so a run on a slow
moment (the same code costing more CPU, the twins' replies later) can be told from a regression.

`--view tui` attaches the dashboard (glovity teleop's TeleopView, drawing into a pseudo-terminal that a
thread drains, at 4 Hz, from the status this loop takes, as `run_teleop` hands it) and `--view plain` the
plain log (1 line/s into the same terminal), so the host's CPU includes the view; the view thread's own
share is printed beside it.

Usage: .venv/bin/python tests/bench/bench_teleop.py [--duration-s 60] [--config configs/sim.toml]
       [--view none|tui|plain]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from targets import Report, machine_speed_ms  # noqa: E402

from glovity.priority import PRIORITIES  # noqa: E402

FT300_HZ = 100.0


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a process (s), from /proc."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class _Terminal:
    """A pseudo-terminal for the view to draw into, its other end drained by a thread (a terminal reading)."""

    def __init__(self) -> None:
        import pty
        import threading

        self.master, slave = pty.openpty()
        self.tty = os.fdopen(slave, "w", buffering=1)
        self._stop = threading.Event()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                if not os.read(self.master, 65536):
                    return
            except OSError:
                return

    def close(self) -> None:
        self._stop.set()
        self.tty.close()
        os.close(self.master)


def ur_servo_pid(rt) -> int | None:
    child = getattr(rt.arm, "_child", None) if rt.arm is not None else None
    return None if child is None else child.proc.pid


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--config", default=None, help="rig config (default: the packaged configs/sim.toml)")
    ap.add_argument("--twin-priority", choices=PRIORITIES, default=None, help="override [twin] priority")
    ap.add_argument("--host-priority", choices=PRIORITIES, default=None, help="override [rig] priority")
    ap.add_argument("--view", choices=("none", "tui", "plain"), default="none", help="attach the dashboard / log")
    args = ap.parse_args()
    term = _Terminal() if args.view != "none" else None

    from glovity.runtime.rig_config import default_config_path, load_rig_config
    from glovity.runtime.runtime import Runtime
    from glovity.world.channels import ControlClient

    cfg = load_rig_config(args.config or default_config_path())
    if cfg.twin is not None and cfg.twin.kind == "world":
        cfg.twin = dataclasses.replace(cfg.twin, operator_start="manual")
        if args.twin_priority is not None:
            cfg.twin = dataclasses.replace(cfg.twin, priority=args.twin_priority)
    if args.host_priority is not None:
        cfg.rig = dataclasses.replace(cfg.rig, priority=args.host_priority)
    glove_hz = float(cfg.twin.glove_loop_hz) if cfg.twin is not None else 100.0
    load0 = os.getloadavg()[0]
    speed0 = machine_speed_ms()
    rt = Runtime(cfg).start()
    view = None
    try:
        if term is not None:
            from rich.console import Console

            from glovity.view.live import TeleopView

            console = Console(file=term.tty, force_terminal=True, width=120, height=50)
            view = TeleopView(None, args.view, None, term.tty, console, keys=False)
            view.start(rt)
        ctl = ControlClient(rt.twin_info["channels"]["control"]).connect() if rt.twin_info.get("channels") else None
        if rt.arm_teleop is not None:
            rt.engage_arm()
        if ctl is not None and cfg.twin.operator != "none":
            ctl.operator("start")
        time.sleep(2.0)  # past the start-up ramps
        for p in (rt.hand_path.hand, rt.hand_path.haptics, rt.wrench_path, rt.arm_teleop):
            if p is not None:
                p.meter.clear()
        out0 = {n: p["outputs"] for n, p in rt.status()["paths"].items()}
        in0 = {n: p["inputs"] for n, p in rt.status()["paths"].items()}
        bus0 = dict(rt.hand_path.bus.stats) if rt.hand_path else {}
        ur_pid = ur_servo_pid(rt)
        ur0 = proc_cpu_s(ur_pid) if ur_pid else None
        cpu0, t0 = time.process_time(), time.monotonic()
        engaged_again = False
        while time.monotonic() - t0 < args.duration_s:
            time.sleep(0.25)
            st = rt.status()  # what run_teleop does, 4 times a second (and hands to the view)
            if view is not None:
                view.update(st)
            if not engaged_again and st.get("task") and st["task"]["results"] and rt.arm_teleop is not None:
                rt.engage_arm()  # the operator's run is over: keep the arm path stepping
                engaged_again = True
        cpu1, t1 = time.process_time(), time.monotonic()
        ur1 = proc_cpu_s(ur_pid) if ur_pid else None
        st = rt.status()
        bus1 = dict(rt.hand_path.bus.stats) if rt.hand_path else {}
        lat = {
            "hand": rt.hand_path.hand.meter.latencies_s() if rt.hand_path else None,
            "haptics": rt.hand_path.haptics.meter.latencies_s() if rt.hand_path else None,
            "wrench": rt.wrench_path.latencies_s() if rt.wrench_path else None,
            "arm": rt.arm_teleop.meter.latencies_s() if rt.arm_teleop else None,
        }
    finally:
        if view is not None:
            view.stop()
        rep_stop = rt.stop()
        if term is not None:
            term.close()
    wall = t1 - t0
    speed1 = machine_speed_ms()
    rep = Report(f"teleop runtime on the world twin, {wall:.0f} s (load average at the start {load0:.1f})")
    device_hz = {"hand": glove_hz, "wrench": FT300_HZ}
    for name, p in st["paths"].items():
        rate = (p["outputs"] - out0.get(name, 0)) / wall
        in_rate = (p["inputs"] - in0.get(name, 0)) / wall
        a = lat[name]
        p50 = float(np.percentile(a, 50) * 1e3) if a is not None and a.size else None
        p99 = float(np.percentile(a, 99) * 1e3) if a is not None and a.size else None
        rep.figure(f"{name}: inputs", in_rate, "Hz")
        if name in device_hz:
            rep.check(
                f"{name}: commands (device rate {device_hz[name]:g} Hz)", rate, ">=", 0.97 * device_hz[name], "Hz"
            )
            rep.check(f"{name}: p99 arrival -> command bytes", p99, "<", 2.0, "ms")
        else:
            rep.figure(f"{name}: commands", rate, "Hz")
            rep.figure(f"{name}: p99 arrival -> command bytes", p99, "ms")
        rep.figure(f"{name}: p50 arrival -> command bytes", p50, "ms")
        rep.figure(f"{name}: safe episodes", p["episodes"])
    if bus1:
        # where the hand path's commands go: one ANGLE_SET per glove frame unless the bus is busy (a frame
        # that comes during a transaction waits for it; a second one replaces it) or the hand did not answer
        keys = ("commands_during_transaction", "commands_during_read", "RH56Timeout", "force_reads")
        d = {k: int(bus1.get(k, 0)) - int(bus0.get(k, 0)) for k in keys}
        rep.figure("hand: frames that came while the RH56 bus was busy", d["commands_during_transaction"] / wall, "Hz")
        rep.figure("hand: ... of them during a read", d["commands_during_read"] / wall, "Hz")
        rep.figure("hand: RH56 force reads (the haptics' input)", d["force_reads"] / wall, "Hz")
        rep.figure("hand: RH56 transactions without a reply in time", d["RH56Timeout"], "")
    host_pct = 100.0 * (cpu1 - cpu0) / wall
    what = {"none": "", "tui": ", the dashboard at 4 Hz included", "plain": ", the plain log included"}[args.view]
    rep.check(f"host process CPU (all its threads{what})", host_pct, "<", 30.0, "% of one core")
    if view is not None:
        vs = view.live.stats()
        rep.figure(f"view thread ({vs['mode']}, {vs['frames']} frames) CPU", vs["cpu_share_pct"], "% of one core")
        rep.figure("view frame CPU p50", vs["frame_cpu_ms_p50"], "ms")
    if ur0 is not None and ur1 is not None:
        ur_pct = 100.0 * (ur1 - ur0) / wall
        rep.figure("UR driver's servo process CPU (ur_rtde, 500 Hz)", ur_pct, "% of one core")
        rep.figure("host incl. the UR servo process", host_pct + ur_pct, "% of one core")
    phys = (st.get("twin") or {}).get("physics") or {}
    rep.figure("twin world real-time factor", phys.get("real_time_factor"))
    rep.figure("machine: reference Python loop before the run (same code, lower is faster)", speed0, "ms")
    rep.figure("machine: ... after it", speed1, "ms")
    rep.figure(f"twin process priority: {(rt.twin_info or {}).get('priority')}", None)
    rep.figure(f"host process priority: {st.get('priority')}", None)
    res = (st.get("task") or {}).get("results") or []
    rep.figure("page flip (scripted operator)", None if not res else float(bool(res[-1].get("success"))))
    rep.figure("left safe (every device read back)", float(rep_stop.left_safe))
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
