"""End to end on twins: glove twin (real firmware) -> GloveLink -> retarget -> RH56 driver ->
RH56 twin, and RH56 twin forces -> haptics -> GloveLink -> the glove twin's ERM PWM duties."""

import contextlib
import json
import time

import pytest
from rh56_support import wait_for

from glovity.devices.glove.link import GloveLink, GloveLinkConfig
from glovity.devices.glove.twin import GloveTwin
from glovity.devices.rh56.bus import HandBus, HandBusConfig
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.devices.rh56.twin import RH56Twin, VirtualObject
from glovity.paths.hand_path import HandPathConfig
from glovity.runtime.hand import HandPath
from glovity.paths.retarget import RetargetCalibration, Retargeter, load_calibration, load_profile

PROFILE = load_profile("rh56_right")
POSE = (PROFILE.pinch_pose["index"], PROFILE.pinch_pose["thumb_bend"], PROFILE.pinch_pose["thumb_rotation"])


@contextlib.contextmanager
def hand_path_on(glove_port: str, hand_port: str):
    """The real link, RH56 driver, bus and hand path between a glove on glove_port and a hand on hand_port."""
    link = GloveLink(GloveLinkConfig(port=glove_port))
    link.connect()
    hand = RH56(RH56Config(port=hand_port))
    bus = HandBus(hand, HandBusConfig(ramp_s=0.2))
    path = HandPath(link, bus, Retargeter(PROFILE, RetargetCalibration(glove_id=link.glove_id)), HandPathConfig())
    try:
        with path:
            yield link, path
    finally:
        hand.close()
        link.close()


@pytest.fixture
def rig():
    with GloveTwin(motion="rest") as glove_twin, RH56Twin(wire_time=False) as hand_twin:
        with hand_path_on(glove_twin.path, hand_twin.path) as (link, path):
            yield glove_twin, hand_twin, link, path


def hand_pinch_dofs(hand_twin):
    return tuple(round(a) for a in hand_twin.angles()[3:])


def test_glove_twin_pinch_closes_the_hand_twins_thumb_and_index_to_the_pinch_pose(rig):
    glove_twin, hand_twin, link, path = rig
    glove_twin.hold_pinch(0.0)
    assert wait_for(lambda: hand_twin.angles()[3] > 800)  # open hand: index open, not the pose
    glove_twin.hold_pinch(1.0)  # the scripted pinch: thumb and index tips touch
    assert wait_for(lambda: link.latest() is not None and link.latest().pinch == 1.0)
    assert wait_for(lambda: hand_pinch_dofs(hand_twin) == POSE)
    assert hand_twin.angle_set()[3:] == POSE
    glove_twin.hold_pinch(0.0)  # and it lets go again
    assert wait_for(lambda: hand_twin.angles()[3] > 800)


def test_squeezing_the_card_drives_the_thumb_and_index_erms_on_the_glove_twin(rig):
    glove_twin, hand_twin, link, path = rig
    # a card between thumb and index, touched before the pinch pose is reached
    hand_twin.set_object(VirtualObject.card(index=POSE[0] + 80, thumb_bend=POSE[1] + 80))
    glove_twin.hold_pinch(0.0)
    assert wait_for(lambda: hand_twin.angles()[3] > 800)  # open: the index is off the card
    sent = path.haptics_sent
    assert wait_for(lambda: path.haptics_sent >= sent + 10)  # 10 haptics updates with the hand open
    assert glove_twin.erm_duty() == [0.0] * 5
    glove_twin.hold_pinch(1.0)
    assert wait_for(lambda: glove_twin.erm_duty()[0] > 0.5 and glove_twin.erm_duty()[1] > 0.5)
    forces = hand_twin.forces_g()
    assert forces[3] > 0 and forces[4] > 0
    duty = glove_twin.erm_duty()
    assert duty[2:] == [0.0, 0.0, 0.0]  # middle, ring, little touch nothing
    glove_twin.hold_pinch(0.0)  # release: the fingers leave the card, the ERMs stop
    assert wait_for(lambda: glove_twin.erm_duty() == [0.0] * 5)


def test_stopping_the_path_leaves_the_glove_erms_off(rig):
    glove_twin, hand_twin, link, path = rig
    hand_twin.set_object(VirtualObject.card(index=POSE[0] + 80, thumb_bend=POSE[1] + 80))
    glove_twin.hold_pinch(1.0)
    assert wait_for(lambda: glove_twin.erm_duty()[1] > 0.5)
    path.stop()
    assert wait_for(lambda: glove_twin.erm_duty() == [0.0] * 5, 1.0)


def test_calibration_captured_from_the_glove_twin_round_trips_through_its_file():
    from glovity.cli.glove import run_calibration
    from glovity.paths.retarget import save_calibration

    poses = {
        "open": dict(bends_deg=[5.0] * 4, thumb_bend_deg=5.0, thumb_rot_deg=5.0, pinch_mm=40.0),
        "fist": dict(bends_deg=[90.0] * 4, thumb_bend_deg=10.0, thumb_rot_deg=5.0, pinch_mm=40.0),
        "thumb_flexed": dict(bends_deg=[5.0] * 4, thumb_bend_deg=55.0, thumb_rot_deg=10.0, pinch_mm=40.0),
        "thumb_opposed": dict(bends_deg=[5.0] * 4, thumb_bend_deg=20.0, thumb_rot_deg=60.0, pinch_mm=40.0),
        "pinch": dict(bends_deg=[45.0, 5.0, 5.0, 5.0], thumb_bend_deg=35.0, thumb_rot_deg=40.0, pinch_mm=0.0),
    }
    with GloveTwin(motion="rest") as glove_twin:
        with GloveLink(GloveLinkConfig(port=glove_twin.path)) as link:

            def settled(pose):
                st = link.latest()
                if st is None:
                    return False
                want = [*pose["bends_deg"], pose["thumb_bend_deg"]]
                got = [*st.bend_deg, st.thumb_bend_deg]
                # the Hall reading too: the fusion now follows the 0.3 s ramp closely (no moving
                # average), so the bends can settle before the magnet reaches the sensor
                touching = pose["pinch_mm"] == 0.0
                return max(abs(a - b) for a, b in zip(want, got)) < 3.0 and (st.pinch >= 0.999) == touching

            def before_step(step, text):
                glove_twin.set_pose(**poses[step])
                # Let the firmware's fusion settle on the new pose (the span checks below judge
                # the result if it does not within the deadline).
                wait_for(lambda: settled(poses[step]), 3.0, 0.02)

            cal = run_calibration(link, link.glove_id, 0.3, before_step, log=lambda m: None)
    assert all(f > o + 20 for o, f in zip(cal.open_bend_deg, cal.fist_bend_deg))
    # The thumb rotation span is measured from the glove (true 10 -> 60 deg), not left at its default.
    assert cal.thumb_rot_opposed_deg - cal.thumb_rot_open_deg == pytest.approx(50.0, abs=10.0)
    assert cal.thumb_bend_closed_deg > cal.thumb_bend_open_deg + 20
    assert cal.pinch_full == pytest.approx(1.0)
    save_calibration(cal)
    assert load_calibration(cal.glove_id) == cal


def test_hand_run_cli_on_twins_streams_status_lines(capsys):
    from glovity.cli.main import main

    assert main(["hand", "run", "--twin", "--duration-s", "1.5", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert len(rows) >= 5
    last = rows[-1]
    assert last["glove_frames"] > 50 and last["bus_writes"] > 50 and last["bus_force_reads"] > 10
    assert not last["hand_lost"] and last["fault"] is None
    assert all(0 <= v <= 1000 for v in last["command"])


def test_haptics_test_cli_pulses_each_erm_of_the_glove_twin_in_order_then_all_off():
    import threading

    from glovity.cli.main import main

    with GloveTwin(motion="rest") as glove_twin:
        seen = []
        done = threading.Event()

        def watch():
            while not done.is_set():
                duty = glove_twin.erm_duty()
                on = [i for i, d in enumerate(duty) if d > 0.5]
                if len(on) == 1 and (not seen or seen[-1] != on[0]):
                    seen.append(on[0])
                time.sleep(0.01)

        t = threading.Thread(target=watch)
        t.start()
        try:
            rc = main(
                [
                    "glove",
                    "haptics-test",
                    "--port",
                    glove_twin.path,
                    "--duty",
                    "0.8",
                    "--pulse-s",
                    "0.25",
                    "--gap-s",
                    "0.05",
                ]
            )
        finally:
            done.set()
            t.join()
        assert rc == 0
        assert seen == [0, 1, 2, 3, 4]  # thumb, index, middle, ring, little
        assert wait_for(lambda: glove_twin.erm_duty() == [0.0] * 5, 1.0)


def test_glove_frames_read_together_command_the_hand_once_from_the_newest():
    # regression: the older of two frames read at once was written to the RH56 (a write and its ack) in
    # front of the newer one, which then waited for the bus
    from glove_fakes import FirmwareLinkGlove

    with FirmwareLinkGlove(rate_hz=30) as glove, RH56Twin(wire_time=False) as hand_twin:
        glove.burst = 3
        with hand_path_on(glove.path, hand_twin.path) as (_link, path):
            assert wait_for(lambda: path.hand.glove_frames >= 60, 10.0)
            frames, superseded = path.hand.glove_frames, path.hand.superseded
            outputs = path.hand.meter.outputs
    assert superseded >= frames // 2  # 2 of every 3 (a burst split over two reads marks fewer)
    assert outputs <= frames - superseded + 2  # one command per read at most (+ the ones in flight)
