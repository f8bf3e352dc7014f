"""The host's CPU priority (`[rig] priority`): the probe doctor uses, doctor's check and fix when the machine
refuses it, and the teleop summary saying what the rig ran at."""

from __future__ import annotations

import os
from types import SimpleNamespace

from glovity import priority
from glovity.cli.main import main
from glovity.runtime.rig_config import default_config_path, load_rig_config
from glovity.runtime.teleop import summary_lines


def test_the_shipped_configs_ask_realtime_for_the_host():
    # measured (bench_teleop, interleaved): the paths' p99 is ~4x lower at SCHED_RR on the 2 shared cores
    assert load_rig_config(default_config_path()).rig.priority == "realtime"


def test_the_priority_probe_asks_on_a_throwaway_thread_and_leaves_the_caller_as_it_was():
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0))
    for p in ("realtime", "high"):
        ok, detail = priority.probe(p)
        assert isinstance(ok, bool) and detail.startswith(p)
    assert priority.probe("normal") == (True, "normal (nothing to ask)")
    after = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0))
    assert after == before


def test_doctor_fails_a_config_whose_realtime_priority_is_refused_and_prints_the_limits_line(monkeypatch, capsys):
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda *a, **k: [])
    monkeypatch.setattr(
        priority, "probe", lambda p: (False, f"{p} refused (SCHED_RR 10 refused (Operation not permitted))")
    )
    rc = main(["doctor", "--config", str(default_config_path())])
    out = capsys.readouterr().out
    assert rc == 1, out
    lines = out.splitlines()
    i = next(i for i, ln in enumerate(lines) if "FAIL  priority realtime" in ln)
    assert "Operation not permitted" in lines[i]
    assert "'@dialout - rtprio 10'" in lines[i + 1] and "/etc/security/limits.d/" in lines[i + 1]


def _summary(prio: dict) -> list[str]:
    st = {"t_s": 1.0, "paths": {}, "priority": prio}
    rep = SimpleNamespace(
        erm_checked=False, hand_health=None, forearm_checked=False, arm_checked=False, twin_stopped=None, twin_exit=None
    )
    rt = SimpleNamespace(config=SimpleNamespace(summary=lambda: "sim"))
    return summary_lines(st, rep, {}, rt, [])


def test_the_teleop_summary_says_when_the_asked_priority_was_refused_and_where_the_fix_is():
    lines = _summary({"asked": "realtime", "got": "normal", "nice": 0, "note": "SCHED_RR 10 refused (EPERM)"})
    line = next(ln for ln in lines if ln.startswith("  priority"))
    assert "asked realtime, got normal: SCHED_RR 10 refused (EPERM)" in line and "glovity doctor" in line
    lines = _summary({"asked": "realtime", "got": "realtime", "nice": 0, "note": ""})
    assert "  priority realtime" in lines


def test_background_work_started_by_a_realtime_rig_drops_to_the_ordinary_policy_at_its_nice():
    import threading

    seen: dict = {}

    def rig_thread() -> None:  # the runtime's calling thread after set_priority("realtime")
        seen["rig"] = priority.set_priority("realtime", "test rig")

        def writer() -> None:  # a thread the rig starts: it inherits the rig's policy
            seen["inherited"] = os.sched_getscheduler(0)
            priority.background(7, "test writer")
            seen["after"] = (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))

        t = threading.Thread(target=writer)
        t.start()
        t.join(5.0)

    t = threading.Thread(target=rig_thread)
    t.start()
    t.join(10.0)
    if seen["rig"]["got"] == "realtime":  # granted here (root or an rtprio limit): the inheritance is real
        assert seen["inherited"] == os.SCHED_RR
    assert seen["after"][0] == os.SCHED_OTHER and seen["after"][1] >= 7
