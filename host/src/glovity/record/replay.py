"""`glovity dataset replay DIR EPISODE`: send a recorded episode's commands to the rig (the twin by default).

What is sent, each stream at its recorded times (relative to the episode's start), through the same
safety limits as teleop:

| stream | to | limits |
|---|---|---|
| `hand_cmd.angles` | the RH56 (`HandBus.command`) | 0..1000 clamped on write, the bus's ramp from the measured angles (`hand.path.bus.ramp_s`) |
| `arm_cmd.tcp_target` | the UR5e (`URDriver.set_target_q`) | from the arm's present TCP: the arm path's box, TCP speed and step limits (`paths.arm_limits.limit_tcp`), IK nearest the last target, the joint range and speed check (`joint_step_ok`), the driver's own joint ramp; the FT300 force stop (`URDriver.note_force` on every compensated sample) |
| `forearm_cmd.goal_deg` | the forearm servos (`Forearm.set_angles_deg`) | clamped to the tighter of the calibrated range and the mapping's safe range (`combined_limits`), the forearm's slew limit and start ramp |
| `erm_cmd.duty` | the glove's ERMs (`GloveLink.send_haptics`) | clamped to 0..`hand.path.haptics.max_duty` |

The devices are opened by the runtime (a `Runtime` whose teleop paths are not started: nothing but the
replay commands them); a device that leaves OK ends the replay. Every exit path (the end, Ctrl-C,
SIGTERM, an error) goes through `Runtime.stop()`: ERMs off and read back, the hand holds, the servos to
neutral with torque off and read back, the arm held and stopped and read back. On the twin the world
runs without the scripted operator. On a real rig (a config without [twin]) it refuses to start
without `confirm_real_rig`.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
from dataclasses import dataclass, field

import numpy as np

from glovity.errors import ConfigError
from glovity.runtime.clock import now
from glovity.runtime.runtime import Runtime

log = logging.getLogger(__name__)

COMMAND_STREAMS = ("hand_cmd", "arm_cmd", "forearm_cmd", "erm_cmd")
TICK_S = 0.005  # the replay loop's period: every stream's due samples go out within this


@dataclass
class ReplayResult:
    exit_code: int
    sent: dict[str, int] = field(default_factory=dict)  # stream -> commands sent
    available: dict[str, int] = field(default_factory=dict)  # stream -> samples in the episode
    skipped: dict[str, str] = field(default_factory=dict)  # stream -> why it was not sent
    clamped: dict[str, int] = field(default_factory=dict)  # stream -> commands changed by a limit
    due: dict[str, int] = field(default_factory=dict)  # stream -> samples whose time came (sent or superseded)
    held: dict[str, int] = field(default_factory=dict)  # stream -> samples not sent: its device was not OK
    hand_angles_start: list | None = None
    hand_angles_end: list | None = None
    duration_s: float = 0.0
    interrupted: bool = False
    problems: list[str] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)  # the summary


class ReplayRuntime(Runtime):
    """The runtime's devices (twins, ports, opening, the tare, the stop with read-back) without the teleop
    paths: the replay is the only thing that commands them."""

    hand_bus = None

    def _start_paths(self) -> None:
        if self.hand is not None:
            from glovity.devices.rh56.bus import HandBus

            pcfg = self.config.hand.extras
            self.hand_bus = HandBus(self.hand, pcfg.bus)
            # the hand path's settings (speed, force threshold), at start and after every reconnect, as in teleop
            self.hand_bus.add_setup(lambda hand: _hand_settings(hand, pcfg))
            self._opened_add("hand_bus", self.hand_bus.stop)
            self.hand_bus.start()
        if self.ft is not None and self.arm is not None:
            self._gravity = self._gravity_fn()
            self.ft.add_listener(self._force_stop)

    def _force_stop(self, sample) -> None:
        from glovity.paths.tare import compensate

        w = sample.wrench if self.tare is None else compensate(sample.wrench, self._gravity(), self.tare)
        try:
            self.arm.note_force(w, sample.t_s)
        except Exception:  # never let the FT reader die
            log.exception("replay: the force stop check failed")

    def stop(self):
        if self.ft is not None and self.arm is not None:
            self.ft.remove_listener(self._force_stop)
        return super().stop()


def _hand_settings(hand, pcfg) -> None:
    if pcfg.speed is not None:
        hand.set_speed(pcfg.speed)
    if pcfg.force_threshold_g is not None:
        hand.set_force_threshold(pcfg.force_threshold_g)


class ArmReplay:
    """Recorded TCP targets -> joint targets through the arm path's limits, starting from the arm's present
    TCP (pure: times passed in)."""

    def __init__(self, path_cfg, q0) -> None:
        from glovity.devices.arm import kinematics as kin

        self.kin = kin
        self.cfg = path_cfg
        self.limited = 0
        self.reset(q0)

    def reset(self, q0) -> None:
        """Start again from joints q0 (where the arm is after it held)."""
        self.q = np.asarray(q0, dtype=float)
        self.t = self.kin.pose_to_matrix(self.kin.fk_pose(self.q, self.cfg.tcp_offset))
        self.last_s: float | None = None

    def step(self, now_s: float, tcp_target) -> np.ndarray | None:
        """The next joint target toward tcp_target, or None (hold) when no step passes the checks."""
        from glovity.paths.arm_limits import joint_step_ok, limit_tcp, tcp_step_ok

        kin, lim = self.kin, self.cfg.limits
        dt = 0.01 if self.last_s is None else max(1e-4, now_s - self.last_s)
        self.last_s = now_s
        desired = kin.pose_to_matrix(np.asarray(tcp_target, dtype=float))
        step_t = limit_tcp(self.t, desired, dt, lim)
        if not np.allclose(step_t, desired, atol=1e-6):
            self.limited += 1
        try:
            q = kin.ik(step_t, self.q, tcp_offset=self.cfg.tcp_offset, limits=self.cfg.joint_limits, config=self.cfg.ik)
        except kin.IKError:
            return None
        if joint_step_ok(self.q, q, dt, lim, self.cfg.joint_limits):
            return None
        got = kin.pose_to_matrix(kin.fk_pose(q, self.cfg.tcp_offset))
        if not tcp_step_ok(self.t, got, dt, lim):
            return None
        self.q, self.t = q, got
        return q


def _replay_config(config_path, rig_config=None):
    from glovity.runtime.rig_config import default_config_path, load_rig_config

    cfg = rig_config or load_rig_config(config_path or default_config_path())
    if cfg.twin is not None and cfg.twin.kind == "world" and cfg.twin.operator != "none":
        cfg = dataclasses.replace(cfg, twin=dataclasses.replace(cfg.twin, operator="none"))
    return cfg


def replay_episode(
    dataset_dir,
    episode: int,
    config: str | None = None,
    confirm_real_rig: bool = False,
    out=None,
    rig_config=None,
    speed: float = 1.0,
) -> ReplayResult:
    """Replay one episode's commands (see the module docstring); returns what was sent and read back."""
    from glovity.record.progress import Progress
    from glovity.record.store import Dataset
    from glovity.runtime.teleop import _readback_lines, _unrecovered

    out = out or sys.stdout
    ds = Dataset(dataset_dir)
    if not 0 <= episode < ds.n_episodes:
        raise ConfigError(f"EPISODE: {episode} is not an episode of {dataset_dir} (allowed: 0..{ds.n_episodes - 1})")
    if not 0.1 <= speed <= 4.0:
        raise ConfigError(f"--speed: {speed} is out of range (allowed: 0.1..4)")
    cfg = _replay_config(config, rig_config)
    if cfg.twin is None and not confirm_real_rig:
        raise ConfigError(
            f"{cfg.source or 'the rig config'}: no [twin]: this replays the episode on the REAL rig; give "
            "--confirm-real-rig to confirm (the same limits as teleop apply)"
        )
    native = ds.native(episode)
    res = ReplayResult(1)
    streams = {}
    for name in COMMAND_STREAMS:
        st = native.get(name)
        res.available[name] = 0 if st is None else st.n
        if st is not None and st.n:
            streams[name] = st
    t0 = ds.episodes[episode]["t_start_s"]
    rt = ReplayRuntime(cfg)
    rt.start()
    interrupted = False
    try:
        plan = _plan(rt, streams, res)
        bar = Progress(
            f"replay episode {episode}", total=sum(len(p[1]) for p in plan.values()), unit="commands", out=out
        )
        if rt.hand_bus is not None:
            fb = rt.hand_bus.feedback()
            res.hand_angles_start = None if fb.angles is None else list(fb.angles)
        interrupted = _run(rt, plan, t0, speed, res, bar)
        bar.close()
        if rt.hand_bus is not None:
            fb = rt.hand_bus.feedback()
            res.hand_angles_end = None if fb.angles is None else list(fb.angles)
    except KeyboardInterrupt:
        interrupted = True
    except Exception as exc:  # noqa: BLE001 - reported; the rig still stops safe below
        res.problems.append(f"replay failed: {type(exc).__name__}: {exc}")
        log.debug("replay failed", exc_info=True)
    finally:
        report = rt.stop()
    res.interrupted = interrupted
    res.problems += _unrecovered(report.devices) + report.problems
    res.problems = list(dict.fromkeys(res.problems))
    res.exit_code = 1 if res.problems else (130 if interrupted else 0)
    where = "the twin" if cfg.twin is not None else "the REAL rig"
    res.lines = [f"replay of episode {episode} of {dataset_dir} on {where} ({res.duration_s:.1f} s)"]
    for name in COMMAND_STREAMS:
        if name in res.skipped:
            res.lines.append(f"  {name:12} not sent: {res.skipped[name]}")
        else:
            n, due, held = res.sent.get(name, 0), res.due.get(name, 0), res.held.get(name, 0)
            res.lines.append(
                f"  {name:12} {n} of {res.available[name]} sent"
                + (f", {held} held while the device was not OK" if held else "")
                + (f" ({due - n - held} superseded by a newer one while the loop was late)" if due > n + held else "")
                + (f", {res.clamped.get(name, 0)} changed by a limit" if res.clamped.get(name) else "")
            )
    if res.hand_angles_start is not None:
        res.lines.append(
            f"  hand angles  {res.hand_angles_start} at the start, {res.hand_angles_end} at the end (it holds there)"
        )
    res.lines.append("  read back after stopping:")
    res.lines += ["    " + ln for ln in _readback_lines(report, rt)]
    res.lines.append("  result   " + ("ok" if not res.problems else "FAILED: " + "; ".join(res.problems)))
    return res


def _plan(rt, streams: dict, res: ReplayResult) -> dict:
    """stream -> (sender, times, values), for the devices this rig has."""
    from glovity.paths.wrench_map import combined_limits

    plan = {}
    cfg = rt.config
    if "hand_cmd" in streams:
        if rt.hand_bus is None:
            res.skipped["hand_cmd"] = "the rig has no [hand]"
        else:
            st = streams["hand_cmd"]

            def hand(v):
                rt.hand_bus.command(tuple(float(x) for x in v), source_t_s=now())
                return False

            plan["hand_cmd"] = (hand, st.t_s, np.asarray(st.values["angles"], float))
    if "forearm_cmd" in streams:
        if rt.forearm is None:
            res.skipped["forearm_cmd"] = "the rig has no [forearm]"
        else:
            _, map_cfg = cfg.wrench
            _, lo, hi = combined_limits(map_cfg, rt.forearm)
            st = streams["forearm_cmd"]
            rt.forearm.restart_ramp()

            def forearm(v):
                c = np.clip(v, lo, hi)
                rt.forearm.set_angles_deg(c)
                return not np.array_equal(c, v)

            plan["forearm_cmd"] = (forearm, st.t_s, np.asarray(st.values["goal_deg"], float))
    if "erm_cmd" in streams:
        if rt.glove is None:
            res.skipped["erm_cmd"] = "the rig has no [glove]"
        else:
            top = cfg.hand.extras.haptics.max_duty if cfg.hand is not None else 1.0
            st = streams["erm_cmd"]

            def erm(v):
                c = np.clip(v, 0.0, top)
                rt.glove.send_haptics(tuple(float(x) for x in c))
                return not np.array_equal(c, v)

            plan["erm_cmd"] = (erm, st.t_s, np.asarray(st.values["duty"], float))
    if "arm_cmd" in streams:
        if rt.arm is None:
            res.skipped["arm_cmd"] = "the rig has no [arm]"
        else:
            path_cfg, _ = cfg.arm.extras
            q0 = rt.arm.status().q_rad
            ar = ArmReplay(path_cfg, q0)
            rt.arm.resume()
            st = streams["arm_cmd"]

            def arm(v):
                t = now()
                n0 = ar.limited
                q = ar.step(t, v)
                if q is None:
                    return True
                rt.arm.set_target_q(q, t)
                return ar.limited > n0

            def restart():
                # after the arm held (a fault, a stop): from where it is now, with the driver resumed
                ar.reset(rt.arm.status().q_rad)
                rt.arm.resume()

            arm.restart = restart
            plan["arm_cmd"] = (arm, st.t_s, np.asarray(st.values["tcp_target"], float))
    return plan


DEVICE_OF = {"hand_cmd": "hand", "forearm_cmd": "forearm", "erm_cmd": "glove", "arm_cmd": "arm"}


def _run(rt, plan: dict, t0: float, speed: float, res: ReplayResult, bar) -> bool:
    """Send every stream's samples when due. As in teleop, a device that is not OK gets nothing (its
    stream's commands are counted as held) and resumes from where it is (ramped) when it is OK again; a
    twin that dies ends the replay. Returns False at the end."""
    idx = {k: 0 for k in plan}
    res.sent = {k: 0 for k in plan}
    res.clamped = {k: 0 for k in plan}
    res.held = {k: 0 for k in plan}
    t_start = now()
    t_last = max((float(p[1][-1]) for p in plan.values()), default=t0)
    wake = threading.Event()
    total = 0
    was_bad: set[str] = set()
    while True:
        el = (now() - t_start) * speed
        health = rt.health()
        bad = {d for d, h in health.items() if h["state"] not in ("ok", "connecting")}
        for d in was_bad - bad:
            _resume(rt, d, plan)
        was_bad = bad
        for k, (send, ts, vals) in plan.items():
            i = idx[k]
            j = int(np.searchsorted(ts, t0 + el, side="right"))
            if j > i:
                if DEVICE_OF[k] in bad:
                    res.held[k] += j - i
                # the newest due sample (a late tick sends the present command, never a burst of old ones)
                elif send(vals[j - 1]):
                    res.clamped[k] += 1
                    res.sent[k] += 1
                else:
                    res.sent[k] += 1
                total += j - i
                res.due[k] = res.due.get(k, 0) + j - i
                idx[k] = j
        bar.update(total)
        died = rt.problems_now()
        if died:
            res.problems += died
            break
        if all(idx[k] >= len(p[1]) for k, p in plan.items()) or t0 + el > t_last + 0.05:
            break
        wake.wait(TICK_S)
    res.duration_s = now() - t_start
    wake.wait(0.2)  # the last commands reach the devices before the stop makes them safe
    return False


def _resume(rt, device: str, plan: dict) -> None:
    """A device OK again: ramp from where it is, as the teleop paths do."""
    if device == "forearm" and rt.forearm is not None:
        rt.forearm.restart_ramp()
    elif device == "hand" and rt.hand_bus is not None:
        rt.hand_bus.restart_ramp()
    elif device == "arm" and "arm_cmd" in plan:
        plan["arm_cmd"][0].restart()
