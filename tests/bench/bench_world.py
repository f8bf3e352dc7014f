"""Benchmark: the world's physics step cost and real-time factor on the page-flip scene, on one core.

Two measurements, both pinned to one CPU:

1. Step cost while the scripted page flip runs (press, slide, the page buckling, the sweep, the page
   falling over: the contact-heaviest stretch of this scene). Only the physics is timed (thread CPU
   time around the world's steps); the numeric IK of the script is not part of the world and is left
   out. Figure: CPU share of real time = mean step cost / timestep. Target: <= 0.2 (real time with a
   5x margin).
2. The real-time thread (`World.start()`) for --realtime-s with the arm at rest: achieved real-time
   factor (simulated / wall seconds) and its CPU share from the thread's own counters. Targets:
   real-time factor 0.98..1.02, CPU share <= 0.2, no backlog resets.

Prints the figures, checks the targets, exits 1 on a miss.
Usage: .venv/bin/python tests/bench/bench_world.py [--seed 4] [--realtime-s 5]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from targets import Report

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "host" / "src"))

MAX_CPU_SHARE = 0.2  # 5x margin on real time


def pin_one_core() -> str:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"cpu {cpu}"
    except (AttributeError, OSError):
        return "not pinned (no sched_setaffinity)"


def bench_scripted(seed: int) -> dict:
    from glovity.world import scripts
    from glovity.world.model import WorldConfig
    from glovity.world.world import HOME_Q_RAD, World

    world = World(WorldConfig(task="page-flip", seed=seed))
    costs: list[float] = []
    ncon: list[int] = []
    advance = world.advance

    def timed_advance(dt_s: float) -> int:
        c0 = time.thread_time()
        n = advance(dt_s)
        costs.append((time.thread_time() - c0) / max(n, 1))
        ncon.append(int(world.data.ncon))
        return n

    world.advance = timed_advance  # the script steps through world.advance
    world.set_hand_targets(scripts.PAGE_FLIP_HAND)
    world.advance(0.6)
    tcp = scripts.tcp_offset_of(world, "index_tip")
    wps = scripts.page_flip_waypoints(seed)
    q = scripts.start_above(world, wps, tcp, HOME_Q_RAD)
    scripts.follow(world, wps, tcp, q)
    status = world.task_status()
    c = np.array(costs) * 1e6
    dt_us = world.timestep_s * 1e6
    return {
        "scene": f"page-flip seed {seed}",
        "timestep_us": dt_us,
        "steps": int(world.stats.steps),
        "step_cost_us_mean": round(float(c.mean()), 1),
        "step_cost_us_p50": round(float(np.percentile(c, 50)), 1),
        "step_cost_us_p99": round(float(np.percentile(c, 99)), 1),
        "step_cost_us_max": round(float(c.max()), 1),
        "contacts_max": int(max(ncon)),
        "cpu_share_of_real_time": round(float(c.mean()) / dt_us, 4),
        "margin_x": round(dt_us / float(c.mean()), 1),
        "page_flipped": bool(status["success"]),
    }


def bench_realtime(seed: int, duration_s: float) -> dict:
    from glovity.world.model import WorldConfig
    from glovity.world.world import World

    world = World(WorldConfig(task="page-flip", seed=seed))
    world.start()
    time.sleep(duration_s)
    world.stop()
    st = world.stats.as_dict()
    return {"scene": f"page-flip seed {seed}, real-time thread, arm at rest", **st}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=4, help="page-flip scene seed (4: album raised 4.7 cm)")
    ap.add_argument("--realtime-s", type=float, default=5.0)
    args = ap.parse_args()
    pinned = pin_one_core()
    import mujoco

    print(f"bench_world: mujoco {mujoco.__version__}, {pinned}")
    a = bench_scripted(args.seed)
    print(json.dumps(a))
    b = bench_realtime(args.seed, args.realtime_s)
    print(json.dumps(b))
    rep = Report("world (MuJoCo, one core)")
    rep.figure("step cost, scripted page flip, mean", a["step_cost_us_mean"], "us")
    rep.figure("step cost, scripted page flip, p50", a["step_cost_us_p50"], "us")
    rep.figure("step cost, scripted page flip, p99", a["step_cost_us_p99"], "us")
    rep.figure("physics step", a["timestep_us"], "us")
    rep.check("scripted page flip succeeded", int(bool(a["page_flipped"])), "==", 1)
    rep.check("CPU share of real time, scripted page flip", a["cpu_share_of_real_time"], "<=", MAX_CPU_SHARE)
    rep.check("real-time factor, real-time thread (low)", b["real_time_factor"], ">=", 0.98)
    rep.check("real-time factor, real-time thread (high)", b["real_time_factor"], "<=", 1.02)
    rep.check("CPU share of real time, real-time thread", b["cpu_share_of_real_time"], "<=", MAX_CPU_SHARE)
    rep.check("backlog resets (thread > 50 ms behind)", b["late_resets"], "==", 0)
    return rep.finish()


if __name__ == "__main__":
    raise SystemExit(main())
