"""The scripted operator's behaviour, in lockstep against the host's algorithms (world/lockstep.py):
fast, no transports. The end-to-end proof is test_teleop_twin_e2e.py and bench_operator.py."""

import numpy as np
import pytest

from glovity.errors import ConfigError
from glovity.world import operator as op
from glovity.world.lockstep import LockstepRig


class CountingSenses(op.Senses):
    """Wraps a Senses and counts what was felt (to pin that feedback off never reads the feedback)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.felt_reads = 0
        self.erm_reads = 0

    def felt_deg(self):
        self.felt_reads += 1
        return self.inner.felt_deg()

    def erm(self):
        self.erm_reads += 1
        return self.inner.erm()

    def truth(self, what):
        return self.inner.truth(what)

    def task_status(self):
        return self.inner.task_status()

    def ft_truth(self):
        return self.inner.ft_truth()


def test_page_flip_by_feel_presses_until_felt_and_flips_the_page():
    rig = LockstepRig("page-flip", seed=4, feedback=True)  # the album's raised half 4.7 cm
    r = rig.run()
    assert r["success"], r
    assert r["contact_felt"] and r["max_erm"] > 0.1 and r["max_felt_deg"] > 5.0
    phases = [p for _, p in r["log"]]
    assert phases[:6] == ["clutch", "reach", "descend", "press", "slide", "lift"]
    assert r["peak_force_n"] < op.FORCE_STOP_N and r["peak_torque_nm"] < op.TORQUE_STOP_NM


def test_feedback_off_never_reads_the_forearm_or_the_erms_and_names_its_failure():
    rig = LockstepRig("page-flip", seed=1, feedback=False)
    spy = CountingSenses(rig.operator.senses)
    rig.operator.senses = spy
    r = rig.run()
    # feedback off: eyes and timers only
    assert spy.erm_reads == 0 and spy.felt_reads == 0
    assert r["contact_felt"] is False and r["max_felt_deg"] == 0.0
    assert r["success"] or r["failure"] in op.FAILURES


def test_operator_sees_with_a_per_run_misjudgement_and_does_not_know_the_alignment():
    a = LockstepRig("page-flip", seed=3, feedback=True).operator
    b = LockstepRig("page-flip", seed=5, feedback=True).operator
    assert not np.allclose(a._bias, b._bias)  # each run misjudges differently
    true_r = op.rz(op.TRACKER_YAW_DEG)
    assert not np.allclose(a.believed_r, true_r)  # a belief, not the calibration
    seen = [a.see("spine") for _ in range(20)]
    truth = a.senses.truth("spine")
    assert np.linalg.norm(np.mean(seen, axis=0) - truth - a._bias) < 0.001  # noise around its bias


def test_operator_config_names_the_bad_field():
    with pytest.raises(ConfigError, match="operator.task"):
        op.OperatorConfig(task="juggle").validate()
    with pytest.raises(ConfigError, match="gain_per_s"):
        op.OperatorConfig(gain_per_s=0.0).validate()


def test_operator_re_clutches_when_the_host_holds_the_arm_after_a_stale_input_and_still_flips():
    """The host holds the arm after a stale input and resumes it only on a re-engage (a false -> true clutch):
    the operator sees its fingertip stand still while its wrist moves on, presses the clutch again, and
    goes on from there (regression: the demo's page flip stalled for good after one tracker stall)."""
    rig = LockstepRig("page-flip", seed=4, feedback=True)
    step = rig.operator.step
    held = []

    def step_with_a_hold(t):
        step(t)
        if rig.operator.phase == "descend" and not held:
            rig.path.disengage()  # what the host's arm path does on a stale tracker: hold, wait for a re-engage
            held.append(t)

    rig.operator.step = step_with_a_hold
    r = rig.run()
    assert held
    assert r["reclutches"] >= 1, r["log"]
    assert any("clutch again" in p for _, p in r["log"]), r["log"]
    assert r["success"], r


def test_operator_does_not_re_clutch_after_a_force_stop():
    rig = LockstepRig("page-flip", seed=4, feedback=True)
    o = rig.operator
    step = o.step

    def step_after_a_force_stop(t):
        if o.phase == "descend":
            o.peak_force_n = max(o.peak_force_n, op.FORCE_STOP_N)  # the host's force stop acted
            rig.path.disengage()
        step(t)

    o.step = step_after_a_force_stop
    r = rig.run()
    assert r["reclutches"] == 0
    assert not r["success"] and r["failure"] == "excessive force stop", r
