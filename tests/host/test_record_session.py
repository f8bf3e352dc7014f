"""`RecordSession` (the API behind `glovity record`) on the world twin, and `glovity dataset replay`:

- every stream of the rig (glove, hand, hand and ERM commands, FT300, forearm commands, tracker, arm, arm
  targets) is stored with exactly the values and timestamps the devices and paths delivered;
- a stall injected on the world's control channel (tracker, FT300) and wrench saturation (the FT300's
  saturation threshold set to 1 N, below the hand's weight) show up in the episode's flags,
  with the world's success detector and the failure type in its record;
- status["record"] follows the schema the dashboard renders;
- replaying the episode to the twin moves the hand to the recorded command and leaves the rig safe."""

import threading
import time
import tomllib

import numpy as np
import pytest
from record_helpers import check_replay_buffer_contract, wait_for

from glovity.record import Dataset
from glovity.record.replay import replay_episode
from glovity.record.session import RecordOptions, RecordSession
from glovity.record.taps import arm_values, ft_values, glove_values, hand_values, pose_values
from glovity.runtime.rig_config import default_config_path, rig_config_from_mapping
from glovity.world.channels import ControlClient

RECORD_KEYS = {"state", "episode", "saved", "discarded", "elapsed_s", "target_s", "streams", "last_flags", "out"}


def saturating_config():
    """configs/sim.toml with the FT300's saturation threshold at its lowest (1 N): the hand's own weight
    (about 6 N on the sensor) is at or beyond it, so the raw wrench saturates on every sample, as a sensor
    at its rated range does (the samples are still used: the path only counts them)."""
    with open(default_config_path(), "rb") as f:
        data = tomllib.load(f)
    data["ft300"]["saturation_force_n"] = 1.0
    data["hand"]["timeout_s"] = 0.25  # a loaded CI machine: the RH56's start-up reads must not time out
    return rig_config_from_mapping(data, "sim.toml (FT300 saturating at 1 N)")


class Truth:
    """What the devices and paths delivered, seen by listeners of our own registered after the taps."""

    def __init__(self, rt):
        self.lock = threading.Lock()
        self.s = {k: [] for k in ("glove", "ft", "forearm_cmd", "hand_cmd", "erm_cmd", "hand", "tracker", "arm")}
        self.arm_cmd = []
        rt.glove.add_listener(lambda st: self._add("glove", st.t_host_s, glove_values(st)))
        wp, hp = rt.wrench_path, rt.hand_path
        prev_cycle, prev_cmd, prev_hap = wp.on_cycle, hp.on_command, hp.on_haptics

        def cycle(info):
            prev_cycle(info)
            if wp.last_command_deg is not None:
                self._add("forearm_cmd", wp.forearm.last_write_t, tuple(float(x) for x in wp.last_command_deg))

        # every FT300 sample, raw and compensated (the rest tare's bias), as the driver delivered it
        rt.ft.add_listener(
            lambda smp: self._add("ft", smp.t_s, ft_values(smp.wrench, rt.compensate_wrench(smp.wrench)))
        )

        def command(t, a):
            prev_cmd(t, a)
            self._add("hand_cmd", t, a)

        def haptics(t, d):
            prev_hap(t, d)
            self._add("erm_cmd", t, d)

        wp.on_cycle, hp.on_command, hp.on_haptics = cycle, command, haptics
        hp.bus.add_listener(
            lambda fb: self._add("hand", fb.t_forces_s, hand_values(fb)) if hand_values(fb) is not None else None
        )
        rt.tracker.add_listener(lambda p: self._add("tracker", p.t_s, pose_values(p)))
        last = [None]

        def arm(st):
            v = arm_values(st)
            if v is not None and st.t_s != last[0]:
                last[0] = st.t_s
                self._add("arm", st.t_s, v)

        rt.arm.add_status_listener(arm)
        at = rt.arm_teleop

        def arm_cmd(_p):
            c = at.last_command
            if c is not None and c.moving and not at.safety.safe:
                with self.lock:
                    self.arm_cmd.append((time.monotonic(), (*c.tcp_pose, *c.q_rad)))

        rt.tracker.add_listener(arm_cmd)

    def _add(self, k, t, v):
        with self.lock:
            self.s[k].append((t, tuple(float(x) for x in v)))

    def window(self, k, rec):
        with self.lock:
            return [(t, v) for t, v in self.s[k] if rec["t_start_s"] <= t <= rec["t_end_s"]]


def flat(st):
    return np.concatenate([np.asarray(st.values[f.name], float).reshape(st.n, -1) for f in st.schema.fields], 1)


@pytest.mark.slow
def test_a_session_on_the_world_twin_records_every_stream_exactly_flags_stalls_and_saturation_and_replays(tmp_path):
    out = tmp_path / "ds"
    cfg = saturating_config()
    s = RecordSession(RecordOptions(out_dir=str(out), episode_s=3.0), rig_config=cfg)
    with s:
        st = s.status()["record"]
        assert set(st) == RECORD_KEYS and st["state"] == "idle" and st["saved"] == 0 and st["elapsed_s"] is None
        assert {"glove", "hand", "hand_cmd", "erm_cmd", "ft", "forearm_cmd", "tracker", "arm", "arm_cmd"} == set(
            st["streams"]
        )
        truth = Truth(s.runtime)
        assert wait_for(lambda: all(len(v) > 5 for k, v in truth.s.items() if k != "erm_cmd"), 30.0)
        assert s.start_episode() == 0
        st = s.status()["record"]
        assert st["state"] == "recording" and st["target_s"] == 3.0 and st["elapsed_s"] >= 0.0
        assert wait_for(lambda: s.elapsed_s() > 1.0, 10.0)  # the stalls in the middle of the episode
        with ControlClient(s.runtime.twin_info["channels"]["control"]) as ctl:
            assert ctl.inject("stall", "tracker", duration_s=0.4)["ok"]
            assert ctl.inject("stall", "ft300", duration_s=0.3)["ok"]
        assert wait_for(lambda: s.elapsed_s() > 3.0, 15.0)
        rep = s.save()
        st = s.status()["record"]
        assert st["state"] == "idle" and st["saved"] == 1 and st["episode"] == 1 and st["last_flags"]
    _check_stopped_safe(s.runtime.report)

    codes = {(f["code"], f["stream"]) for f in rep.flags}
    assert ("stale", "tracker") in codes and ("stale", "ft") in codes, rep.flags
    assert ("saturated", "ft") in codes, rep.flags
    sat = rep.quality["streams"]["ft"]["saturated"]
    assert sat["wrench_raw"] > 0.9 * rep.quality["streams"]["ft"]["samples"], sat
    assert not rep.ok and st["last_flags"] == [
        f["code"] + (f" {f['stream']}" if f["stream"] else "") for f in rep.flags
    ]
    assert isinstance(rep.quality["success"], bool)  # the world's detector was read
    if not rep.quality["success"]:
        assert rep.quality["failure"] and ("unsuccessful", None) in codes
    rec = rep.record
    assert "detector" in rec["meta"]["world"] and rec["meta"]["arm_engaged_at_start"] is not None

    ds = Dataset(out)
    check_replay_buffer_contract(ds.path)
    nat = ds.native(0)
    rec = ds.episodes[0]
    for name in truth.s:
        sent = truth.window(name, rec)
        got = nat[name]
        # the haptics path sends once per force read of the RH56, which a loaded machine slows to a few per s
        assert got.n == len(sent) > (0 if name in ("erm_cmd", "hand") else 5), (name, got.n, len(sent))
        np.testing.assert_array_equal(got.t_s, [t for t, _ in sent], err_msg=name)
        np.testing.assert_array_equal(flat(got), np.array([v for _, v in sent]), err_msg=name)
    # the arm's targets: the same commands, stamped on the tracker thread right after the path sent them
    # (none when a stall on this loaded machine made the arm hold before the episode began: it holds until
    # re-engaged, and the scripted operator does not re-clutch)
    # This copy is stamped after the recorder's, so near the episode's ends it can fall on the other side of a
    # boundary (a flake under load: 178 recorded, 177 in the window): the recorded rows are a run of these
    # commands, in order, each up to lag_s after its recorded stamp, and every command sent well inside the
    # episode is among them.
    lag_s = 0.1
    with truth.lock:
        cmds = list(truth.arm_cmd)
    ac = nat["arm_cmd"]
    inside = [i for i, (t, _) in enumerate(cmds) if rec["t_start_s"] + lag_s <= t <= rec["t_end_s"]]
    if ac.n == 0:
        assert not inside, len(inside)
    else:
        got_v, got_t = flat(ac), ac.t_s

        def run_at(k: int) -> bool:
            run = cmds[k : k + ac.n]
            lag = np.array([t for t, _ in run]) - got_t
            return bool(
                np.array_equal(got_v, np.array([v for _, v in run])) and np.all(lag >= 0) and np.all(lag < lag_s)
            )

        starts = [k for k in range(len(cmds) - ac.n + 1) if run_at(k)]
        assert starts, (ac.n, len(cmds))
        assert all(starts[0] <= i < starts[0] + ac.n for i in inside), (starts[0], ac.n, inside[:1], inside[-1:])

    # replay the episode to the twin: the hand goes to what was commanded, and every device is left safe
    res = replay_episode(out, 0, rig_config=cfg)
    assert not [p for p in res.problems if p.startswith("replay")], res.lines
    assert res.exit_code == (1 if res.problems else 0), res.lines
    for name in ("hand_cmd", "forearm_cmd", "erm_cmd", "arm_cmd"):  # every recorded command went out (or was held)
        assert res.available[name] == nat[name].n
        if nat[name].n:
            assert res.sent[name] + res.held[name] > 0, (name, res.lines)
    assert res.sent["hand_cmd"] > 0
    last = np.asarray(nat["hand_cmd"].values["angles"][-1], float)
    start, end = np.asarray(res.hand_angles_start, float), np.asarray(res.hand_angles_end, float)
    far = np.abs(start - last) > 100
    assert far.any(), (start, last)  # the twin's hand started elsewhere (open)
    # each of those DOFs covered most of the way to the recorded command (not all of it, maybe: the bus's 1 s
    # start ramp and how fast the loaded world runs its fingers)
    gained = (np.abs(start - last) - np.abs(end - last))[far]
    assert np.all(gained > 0.5 * np.abs(start - last)[far]), (start, end, last)
    assert any(ln.strip().startswith("servos       Torque Enable") for ln in res.lines), res.lines
    assert any(ln.strip().startswith("arm          ") for ln in res.lines), res.lines


def _check_stopped_safe(rep):
    """The session's stop went through the runtime's: every device was made safe and read back. (Whether the
    read-back confirms it is the runtime's claim, checked by its own tests; on this loaded machine a late
    servo reply has made it report a servo as not confirmed, which it must then say, naming the device.)"""
    assert rep.erm_checked and rep.forearm_checked and rep.arm_checked
    assert rep.erm_applied == (0.0,) * 5
    assert rep.arm_left_safe is True, rep.arm_detail
    for p in rep.problems:
        assert p.startswith(("forearm on", "glove on", "UR5e at")), p
