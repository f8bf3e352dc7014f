"""Benchmark: the scripted operator's tasks end to end through the real host stack, seeded trials.

Each trial is what `glovity teleop --config configs/sim.toml` runs, with the task, seed and feedback of
the trial: the teleop runtime (`glovity.runtime.runtime.Runtime`) in this process (GloveLink -> hand path
-> RH56, RH56 forces -> glove ERMs, FT300 -> wrench path -> forearm, RemoteTracker -> arm path -> URDriver
with the FT300 force stop, every driver, watchdog and read-back) and `glovity twin world` in its own
process (world, UR, FT300, RH56, glove and forearm twins, the scripted operator). The operator starts by
itself once the arm program runs and the forearm holds torque (`operator_start = "auto"`); the trial
waits for its result, then stops the runtime (every device read back safe) and the twin.

Page flip: seeds 0..N-1 (the album's raised half, 0..5 cm, is drawn from the seed), with the feedback
on and off in the same run. Handover and pinch: --other-trials seeds each, feedback on and off.
Per trial it records success, the failure type (slipped, excessive force stop, dropped, ...), the peak
FT300 wrench, the twin process's real-time factor (with everything hosted and this host running), the
glove's STATE rate at the host, the safe episodes per path, whether every device was read back safe,
and the machine's load average.

Targets (exit 1 on a miss):
- page flip with feedback: >= 75% of the N trials succeed. Why 75%: the lockstep stand-in
  (world/lockstep.py) flips 7 of 8 seeds; through the real stack the transport delays and filters add
  lag to the operator's press regulation, and the host's force stop (40 N / 8 N*m, what the page flip
  needs) is close to the buckling forces (25-35 N); the operator misjudges heights by 3 mm (sd), so a
  trial or two in eight may end in a force stop or a slip. Below 75% the feedback is not doing its job.
- page flip: feedback on succeeds at least as often as feedback off (the comparison, same seeds);
- every trial's devices read back safe after the stop;
- twin process real-time factor >= 0.98 in every trial; glove STATE rate >= 97% of its 100 Hz.
Handover and pinch outcomes are printed (counts and failure types), not gated: see world/README.md
(the world's RH56 model flexes its fingers toward the back of the hand, so no grasp can close on an
object; the scripts run and report their failure).

Usage: .venv/bin/python tests/bench/bench_operator.py [--trials 8] [--other-trials 2] [--json]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from targets import Report  # noqa: E402

PAGE_FLIP_SUCCESS_MIN = 0.75
RTF_MIN = 0.98
GLOVE_RATE_MIN_HZ = 97.0


def trial(task: str, seed: int, feedback: bool, timeout_s: float = 90.0) -> dict:
    """One seeded run of `glovity teleop` on configs/sim.toml with this task, seed and feedback."""
    from glovity.runtime.rig_config import default_config_path, load_rig_config
    from glovity.runtime.runtime import Runtime
    from glovity.world import scenes

    cfg = load_rig_config(default_config_path())
    cfg.twin = dataclasses.replace(cfg.twin, task=task, operator=task, seed=seed, feedback=feedback)
    t0 = time.monotonic()
    rt = Runtime(cfg)
    r = None
    glove_hz = episodes = None
    try:
        rt.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and r is None:
            time.sleep(0.25)
            st = rt.status()  # what the live view does, 4 times a second
            res = rt.twin.operator_results()
            r = res[-1] if res else None
            if rt.twin.died() is not None:
                break
        glove_hz = rt.glove.stats["rate_hz"]
        episodes = {n: p["episodes"] for n, p in st["paths"].items()}
    finally:
        rep = rt.stop()
    stopped = rep.twin_stopped
    out = {
        "task": task,
        "seed": seed,
        "feedback": feedback,
        "success": bool(r and r["success"]),
        "failure": (r or {}).get("failure", "no result") if not (r and r["success"]) else None,
        "peak_force_n": (r or {}).get("peak_force_n"),
        "peak_torque_nm": (r or {}).get("peak_torque_nm"),
        "duration_s": (r or {}).get("duration_s"),
        "rtf": None if stopped is None else stopped["physics"]["real_time_factor"],
        "late_resets": None if stopped is None else stopped["physics"]["late_resets"],
        "glove_hz": glove_hz,
        "safe_episodes": episodes,
        "left_safe": rep.left_safe,
        "problems": rep.problems,
        "wall_s": round(time.monotonic() - t0, 1),
        "attempts": (r or {}).get("attempts"),
        "reclutches": (r or {}).get("reclutches"),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    if task == "page-flip":
        out["raise_cm"] = round(100 * scenes.page_raise_m(seed), 2)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=8, help="page-flip seeds per feedback setting")
    ap.add_argument("--other-trials", type=int, default=2, help="handover and pinch seeds per feedback setting")
    ap.add_argument("--json", action="store_true", help="print every trial as a JSON line")
    a = ap.parse_args()
    rows = []
    plan = [("page-flip", s, fb) for s in range(a.trials) for fb in (True, False)]
    plan += [(t, s, fb) for t in ("handover", "pinch") for s in range(a.other_trials) for fb in (True, False)]
    for task, seed, fb in plan:
        r = trial(task, seed, fb)
        rows.append(r)
        print(json.dumps(r) if a.json else _line(r), flush=True)

    rep = Report("scripted operator through the host stack")
    for task in ("page-flip", "handover", "pinch"):
        for fb in (True, False):
            sel = [r for r in rows if r["task"] == task and r["feedback"] == fb]
            if not sel:
                continue
            ok = sum(r["success"] for r in sel)
            fails = collections.Counter(r["failure"] for r in sel if not r["success"])
            name = f"{task} feedback {'on' if fb else 'off'}: successes of {len(sel)}"
            if task == "page-flip" and fb:
                rep.check(name, ok / len(sel), ">=", PAGE_FLIP_SUCCESS_MIN, f"(= {ok}/{len(sel)})")
            else:
                rep.figure(name, ok / len(sel), f"(= {ok}/{len(sel)})")
            rep.figure(f"{task} feedback {'on' if fb else 'off'}: failures", len(sel) - ok, json.dumps(dict(fails)))
    pf_on = [r["success"] for r in rows if r["task"] == "page-flip" and r["feedback"]]
    pf_off = [r["success"] for r in rows if r["task"] == "page-flip" and not r["feedback"]]
    if pf_on:
        rep.check("page-flip successes, feedback on minus off", sum(pf_on) - sum(pf_off), ">=", 0, "trials")
        raises = [r["raise_cm"] for r in rows if r["task"] == "page-flip"]
        rep.figure("page-flip album raise covered, min", min(raises), "cm")
        rep.figure("page-flip album raise covered, max", max(raises), "cm")
    rep.check("trials with every device read back safe", sum(r["left_safe"] for r in rows), "==", len(rows))
    rtfs = [r["rtf"] for r in rows if r["rtf"] is not None]
    rep.check(
        "twin process real-time factor, worst trial", min(rtfs) if len(rtfs) == len(rows) else None, ">=", RTF_MIN
    )
    rep.figure("twin process real-time factor, median", sorted(rtfs)[len(rtfs) // 2] if rtfs else None)
    gh = [r["glove_hz"] for r in rows if r["glove_hz"] is not None]
    rep.check(
        "hosted glove STATE rate at the host, worst trial",
        min(gh) if len(gh) == len(rows) else None,
        ">=",
        GLOVE_RATE_MIN_HZ,
        "Hz",
    )
    return rep.finish()


def _line(r: dict) -> str:
    extra = f" raise {r['raise_cm']:.1f} cm" if "raise_cm" in r else ""
    res = "success" if r["success"] else f"FAILED ({r['failure']})"
    return (
        f"{r['task']:9s} seed {r['seed']:2d} feedback {'on ' if r['feedback'] else 'off'}{extra}: {res}; "
        f"peak {r['peak_force_n']} N / {r['peak_torque_nm']} N*m; rtf {r['rtf']} ({r['late_resets']} resets); "
        f"glove {r['glove_hz']} Hz; {r['attempts']} attempt(s), {r['reclutches']} re-clutch(es); safe episodes {r['safe_episodes']}; "
        f"left safe {r['left_safe']}{'' if r['left_safe'] else ' ' + repr(r['problems'])}; load {r['load_avg_1min']}; {r['wall_s']} s"
    )


if __name__ == "__main__":
    sys.exit(main())
