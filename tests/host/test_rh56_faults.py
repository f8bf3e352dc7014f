"""Faults of the RH56 on the whole hand path: glove twin (real firmware) -> GloveLink -> HandPath
-> RH56 driver -> RH56 twin on a stable path, and the twin's forces -> ERMs on the glove twin.

One test per fault kind (the port vanishes, a stall, a garbage burst, the hand returns
power-cycled): the fault is reported with the port, only the hand path goes safe within 100 ms
(the glove's ERMs go off while the glove link keeps streaming; the hand holds its last command),
and it recovers. Then the second opener and the exit code of `glovity hand run`.
"""

import os
import subprocess
import sys
import threading
import time

import pytest
from rh56_support import wait_for

from glovity.devices.glove.link import GloveLink, GloveLinkConfig
from glovity.devices.glove.twin import GloveTwin
from glovity.devices.health import LinkState
from glovity.devices.rh56.bus import HandBus, HandBusConfig
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.devices.rh56.twin import RH56Twin, VirtualObject
from glovity.paths.hand_path import HandPathConfig
from glovity.runtime.hand import HandPath
from glovity.paths.retarget import RetargetCalibration, Retargeter, load_profile

PROFILE = load_profile("rh56_right")
POSE = (PROFILE.pinch_pose["index"], PROFILE.pinch_pose["thumb_bend"], PROFILE.pinch_pose["thumb_rotation"])
CARD = VirtualObject.card(index=POSE[0] + 80, thumb_bend=POSE[1] + 80)
SAFE_WITHIN_S = 0.100
OFF = [0.0] * 5


@pytest.fixture(scope="module")
def glove():
    with GloveTwin(motion="rest") as gt:
        link = GloveLink(GloveLinkConfig(port=gt.path))
        link.connect()
        try:
            yield gt, link
        finally:
            link.close()


@pytest.fixture
def rig(glove):
    gt, link = glove
    ht = RH56Twin(wire_time=True, obj=CARD)
    ht.use_stable_path()  # like /dev/serial/by-id: the same name when the adapter comes back
    with ht:
        hand = RH56(RH56Config(port=ht.path))
        bus = HandBus(hand, HandBusConfig(ramp_s=0.2))
        cfg = HandPathConfig(speed=700, force_threshold_g=900)
        path = HandPath(link, bus, Retargeter(PROFILE, RetargetCalibration(glove_id=link.glove_id)), cfg)
        try:
            with path:
                gt.hold_pinch(1.0)  # squeeze the card: thumb and index ERMs on
                assert wait_for(lambda: gt.erm_duty()[0] > 0.5 and gt.erm_duty()[1] > 0.5)
                yield gt, link, ht, hand, path
        finally:
            gt.hold_pinch(0.0)
            hand.close()
        assert wait_for(lambda: gt.erm_duty() == OFF)


def safe_after(gt, path, inject) -> float:
    """Seconds from the fault to the hand path's safe action (all-off sent to the glove); the
    glove twin's ERMs must then read off too (its firmware applies it at its next loop)."""
    path.last_safe = None
    t0 = time.monotonic()
    inject()
    # (last_safe has the exact time; polling gently leaves the CPU to the threads being measured)
    assert wait_for(lambda: path.last_safe is not None and path.last_safe[1] >= t0, 2.0, 0.01)
    assert wait_for(lambda: gt.erm_duty() == OFF, 2.0), "the glove's ERMs did not go off"
    return path.last_safe[1] - t0


def assert_only_the_hand_path_is_safe(gt, link, ht, path, state):
    """While the hand is faulty: the glove link keeps streaming untouched, the ERMs stay off,
    no new command reaches the hand (it holds its last one), and the status says why, naming the port."""
    frames, reconnects = link.stats["states"], link.stats["reconnects"]
    held, writes = ht.angle_set(), ht.stats.angle_writes
    assert wait_for(lambda: link.stats["states"] >= frames + 20)  # 0.2 s of glove frames
    assert not link.is_stale() and link.stats["reconnects"] == reconnects
    assert gt.erm_duty() == OFF
    assert ht.angle_set() == held and ht.stats.angle_writes == writes
    st = path.status()
    assert st["hand_health"] == state.value and ht.path in st["fault"] and "hand id 1" in st["fault"]


def assert_recovers(gt, ht, path, since):
    assert wait_for(lambda: path.health().state is LinkState.OK)
    recovered_s = time.monotonic() - since
    assert wait_for(lambda: gt.erm_duty()[1] > 0.5)  # squeezing drives the ERMs again
    assert wait_for(lambda: ht.angle_set()[3:] == POSE)  # and the hand follows the glove again
    return recovered_s


def test_the_port_vanishing_is_reported_with_the_port_the_hand_path_goes_safe_and_it_recovers(rig):
    gt, link, ht, hand, path = rig
    safe_s = safe_after(gt, path, ht.unplug)
    assert safe_s <= SAFE_WITHIN_S
    h = path.health()
    assert h.state is LinkState.LOST and ht.path in h.message and "unplugged" in h.message
    assert path.status()["hand_lost"]
    assert_only_the_hand_path_is_safe(gt, link, ht, path, LinkState.LOST)
    t = time.monotonic()
    ht.replug()
    assert_recovers(gt, ht, path, t)
    assert path.health().recoveries == 1 and not path.health().unrecovered


def test_a_stalled_hand_is_reported_with_the_port_the_hand_path_goes_safe_and_it_recovers(rig):
    gt, link, ht, hand, path = rig
    safe_s = safe_after(gt, path, ht.stall)
    assert safe_s <= SAFE_WITHIN_S
    assert "no reply" in path.health().message and ht.path in path.health().message
    # Five failed transactions in a row: the hand counts as lost (it stopped answering).
    assert wait_for(lambda: path.health().state is LinkState.LOST)
    assert "stopped answering" in path.health().message
    assert_only_the_hand_path_is_safe(gt, link, ht, path, LinkState.LOST)
    t = time.monotonic()
    ht.stall(False)
    assert_recovers(gt, ht, path, t)


def test_a_garbage_burst_is_dropped_and_counted_and_noise_instead_of_replies_makes_the_path_safe(rig):
    gt, link, ht, hand, path = rig
    # Line noise between and around replies: dropped and counted, never acted on.
    before = hand.counters
    for k in range(5):
        ht.inject_garbage(2000, seed=k)
    assert wait_for(
        lambda: (
            lambda n: n["garbage_bytes"] + n["stale_bytes"] >= before["garbage_bytes"] + before["stale_bytes"] + 9000
        )(hand.counters)
    )
    assert wait_for(lambda: path.health().state is LinkState.OK)
    fb = path.bus.feedback()
    assert all(0 <= a <= 1000 for a in fb.angles) and fb.error == (0,) * 6 and not fb.holding
    assert ht.angle_set()[3:] == POSE
    # A babbling line: only noise comes back, no reply at all.
    stop = threading.Event()

    def babble():
        k = 0
        while not stop.is_set():
            ht.inject_garbage(64, seed=k)
            k += 1
            time.sleep(0.002)

    th = threading.Thread(target=babble)

    def start_babbling():
        ht.stall()
        th.start()

    try:
        safe_s = safe_after(gt, path, start_babbling)
        assert safe_s <= SAFE_WITHIN_S
        msg = path.health().message
        assert ht.path in msg and "garbage" in msg
        assert wait_for(lambda: path.health().state is LinkState.LOST)
        assert_only_the_hand_path_is_safe(gt, link, ht, path, LinkState.LOST)
    finally:
        stop.set()
        th.join()
    t = time.monotonic()
    ht.stall(False)
    assert_recovers(gt, ht, path, t)
    assert hand.counters["garbage_bytes"] > 0


def test_a_power_cycled_hand_that_returns_gets_its_settings_again_and_is_ramped_from_where_it_is(rig):
    gt, link, ht, hand, path = rig
    assert wait_for(lambda: ht._speed == [700] * 6 and ht._force_set == [900] * 6)
    assert safe_after(gt, path, ht.unplug) <= SAFE_WITHIN_S
    gt.hold_pinch(0.0)  # the operator opens the hand while the robot hand is away
    assert wait_for(lambda: path.last_command[3] > 800)
    t = time.monotonic()
    ht.replug()  # the hand was power-cycled: SPEED_SET and FORCE_SET are back at 1000
    assert wait_for(lambda: path.health().state is LinkState.OK)
    recovered_s = time.monotonic() - t
    assert recovered_s < 1.0
    assert ht.stats.power_cycles == 1
    assert wait_for(lambda: ht._speed == [700] * 6 and ht._force_set == [900] * 6)
    # The first command after the return is ramped from the measured pinch pose to the open hand.
    assert wait_for(lambda: ht.angle_set()[3] > 800)
    index = [v[3] for _, name, v in list(ht.stats.write_log) if name == "ANGLE_SET"]
    steps = index[index.index(POSE[0]) :] if POSE[0] in index else index
    assert len([x for x in steps if POSE[0] < x < 800]) >= 3
    h = path.health()
    assert h.losses == 1 and h.recoveries == 1 and "lost 1 time(s), recovered 1 time(s)" in path.summary()


def test_a_second_opener_of_the_hand_port_is_refused_with_the_pid_and_the_first_keeps_working(rig):
    gt, link, ht, hand, path = rig
    proc = subprocess.run(
        [sys.executable, "-m", "glovity", "hand", "monitor", "--port", ht.path, "--duration-s", "0.2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert f"port {ht.path} is in use by PID {os.getpid()}" in proc.stderr
    assert "24 V" not in proc.stderr and "Traceback" not in proc.stderr
    writes = path.bus.stats["writes"]
    assert wait_for(lambda: path.bus.stats["writes"] > writes + 20)
    assert wait_for(lambda: path.health().state is LinkState.OK and gt.erm_duty()[1] > 0.5)


@pytest.mark.parametrize("replug", [False, True], ids=["lost-for-good", "lost-and-back"])
def test_hand_run_exits_non_zero_and_says_so_when_the_hand_is_lost_and_not_recovered(capsys, replug):
    from glovity.cli.main import main

    ht = RH56Twin(obj=CARD)
    ht.use_stable_path()
    with GloveTwin(motion="rest") as gt, ht:

        def fault():
            # Unplug once the run is under way, and maybe plug back in.
            wait_for(lambda: ht.stats.angle_writes > 20, 10.0)
            ht.unplug()
            if replug:
                time.sleep(0.3)  # the adapter stays away a while (a scripted fault, not a wait)
                ht.replug()

        th = threading.Thread(target=fault)
        th.start()
        try:
            rc = main(["hand", "run", "--glove-port", gt.path, "--hand-port", ht.path, "--duration-s", "2"])
        finally:
            th.join()
    out = capsys.readouterr().out.splitlines()
    summary = out[-1]
    if replug:
        assert rc == 0 and "hand ok at the end; lost 1 time(s), recovered 1 time(s)" in summary
    else:
        assert rc == 1
        assert summary.startswith("hand LOST at the end and not recovered") and ht.path in summary
