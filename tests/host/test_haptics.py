"""Force -> ERM mapping, and the hand path's haptics safety with the RH56 twin.

The HandPath tests drive the path with a GloveLink stand-in (a test double of
the glove link's interface); the real RH56 driver talks to the RH56 twin on a
pty. The end-to-end test with the glove twin is in test_hand_e2e.py.
"""

import pytest
from hypothesis import given, strategies as st
from rh56_support import GloveStandIn, wait_for

from glovity.config import from_mapping
from glovity.devices.rh56.bus import HandBus, HandBusConfig
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.devices.rh56.twin import RH56Twin, VirtualObject
from glovity.errors import ConfigError
from glovity.paths.hand_path import HandPathConfig
from glovity.runtime.hand import HandPath
from glovity.paths.haptics import OFF, HapticsConfig, force_to_duty, rh56_forces_to_erm
from glovity.paths.retarget import RetargetCalibration, Retargeter, load_profile

CFG = HapticsConfig(dead_zone_g=50, saturation_g=550, min_duty=0.2, max_duty=0.9)


def test_forces_inside_the_dead_zone_give_no_vibration():
    assert force_to_duty(0, CFG) == 0.0
    assert force_to_duty(50, CFG) == 0.0
    assert force_to_duty(-300, CFG) == 0.0  # signed int16 offset below zero
    assert force_to_duty(float("nan"), CFG) == 0.0


def test_duty_is_linear_between_dead_zone_and_saturation():
    assert force_to_duty(300, CFG) == pytest.approx(0.2 + 0.7 * 0.5)
    assert force_to_duty(550, CFG) == pytest.approx(0.9)
    assert force_to_duty(5000, CFG) == 0.9


@given(a=st.floats(-2000, 2000), b=st.floats(-2000, 2000))
def test_duty_is_monotone_and_bounded(a, b):
    lo, hi = sorted((a, b))
    assert 0.0 <= force_to_duty(lo, CFG) <= force_to_duty(hi, CFG) <= CFG.max_duty


def test_rh56_force_order_maps_onto_the_glove_erm_order():
    cfg = HapticsConfig(dead_zone_g=0, saturation_g=1000)
    #                little ring middle index thumb_bend thumb_rot
    duty = rh56_forces_to_erm([100, 200, 300, 400, 500, 600], cfg)
    # thumb (max of bend and rotation), index, middle, ring, little
    assert duty == pytest.approx((0.6, 0.4, 0.3, 0.2, 0.1))


def test_haptics_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="saturation_g"):
        from_mapping(HapticsConfig, {"dead_zone_g": 100, "saturation_g": 50})
    with pytest.raises(ConfigError, match="min_duty"):
        from_mapping(HapticsConfig, {"min_duty": 0.5, "max_duty": 0.4})
    with pytest.raises(ConfigError, match="haptics_rate_hz"):
        from_mapping(HandPathConfig, {"haptics_rate_hz": 20})
    with pytest.raises(ConfigError, match=r"max_duty: 5\.0 is out of range \(allowed: 0\.\.1\)"):
        from_mapping(HapticsConfig, {"max_duty": 5})
    with pytest.raises(ConfigError, match=r"haptics\.dead_zone_g: must be a finite number"):
        from_mapping(HandPathConfig, {"haptics": {"dead_zone_g": float("nan")}})


# -- the path, with a glove stand-in ----------------------------------------------


@pytest.fixture
def rig():
    with RH56Twin(wire_time=False, obj=VirtualObject.cylinder(contact=600)) as twin:
        hand = RH56(RH56Config(port=twin.path, timeout_s=0.05))
        bus = HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.005, max_consecutive_failures=2))
        glove = GloveStandIn()
        path = HandPath(
            glove,
            bus,
            Retargeter(load_profile("rh56_right"), RetargetCalibration()),
            HandPathConfig(haptics=HapticsConfig(dead_zone_g=20, saturation_g=500)),
        )
        try:
            with path:
                yield twin, glove, path
        finally:
            glove.pause()
            hand.close()


def squeeze(twin, glove, path):
    """Full fist on the cylinder until the four fingers' ERMs vibrate."""
    glove.stream(90.0)
    assert wait_for(lambda: all(d > 0.5 for d in path.last_duty[1:]))


def test_squeezing_the_object_vibrates_the_fingers_that_touch_it(rig):
    twin, glove, path = rig
    squeeze(twin, glove, path)  # index, middle, ring, little squeeze the cylinder
    assert max(twin.forces_g()[:4]) > 0
    assert twin.angles()[0] == 600


def test_open_hand_in_free_air_keeps_the_erms_off(rig):
    twin, glove, path = rig
    glove.stream(0.0)
    assert wait_for(lambda: path.haptics_sent >= 30 and path.bus.stats["force_reads"] >= 10)
    assert path.last_duty == OFF
    assert all(d == OFF for d in glove.duties())


def test_a_stale_glove_turns_the_erms_off(rig):
    twin, glove, path = rig
    squeeze(twin, glove, path)
    glove.pause()  # no more glove frames: within the stale budget the ERMs go off and stay off
    assert wait_for(lambda: path.last_duty == OFF, 1.0)
    assert twin.angle_set() == path.last_command  # the hand holds its last command


def test_losing_the_hand_turns_the_erms_off(rig):
    twin, glove, path = rig
    squeeze(twin, glove, path)
    twin.drop_replies(10_000)
    assert wait_for(lambda: path.bus.feedback().lost and path.last_duty == OFF, 2.0)
    assert path.status()["hand_health"] == "lost" and twin.path in path.status()["fault"]


def test_stopping_the_path_sends_erms_off_last(rig):
    twin, glove, path = rig
    squeeze(twin, glove, path)
    path.stop()
    assert glove.duties()[-1] == OFF


def test_hand_fault_holds_the_last_safe_command_while_the_glove_keeps_closing(rig):
    twin, glove, path = rig
    glove.stream(30.0)
    assert wait_for(lambda: path.bus.feedback().commanded is not None and path.bus.stats["writes"] > 10)
    twin.inject_error(3, 0x01)  # index stall
    assert wait_for(lambda: path.bus.feedback().holding, 1.0)
    held = twin.angle_set()
    glove.stream(90.0)
    writes = path.bus.stats["writes"]
    assert wait_for(lambda: path.bus.stats["writes"] > writes + 20)
    assert twin.angle_set() == held
    assert "stall" in path.status()["fault"] and path.status()["hand_health"] == "fault"
    assert path.last_duty == OFF  # the hand path's safe state: the ERMs are off too


def test_full_pinch_from_the_glove_puts_the_hand_twin_exactly_in_the_pinch_pose(rig):
    twin, glove, path = rig
    twin.set_object(None)
    glove.stream(20.0, pinch=1.0)  # fingers only lightly bent, but the Hall says tips touch
    pose = load_profile("rh56_right").pinch_pose
    want = (pose["index"], pose["thumb_bend"], pose["thumb_rotation"])
    assert wait_for(lambda: tuple(round(a) for a in twin.angles()[3:]) == want)
    assert twin.angle_set()[3:] == want


def test_a_failed_transaction_turns_the_erms_off_at_once_and_they_come_back_when_the_hand_answers(rig):
    twin, glove, path = rig
    squeeze(twin, glove, path)
    n = len(glove.duties())
    twin.drop_replies(1)
    assert wait_for(lambda: OFF in glove.duties()[n:])
    assert path.last_safe is not None and path.last_safe[1] - path.last_safe[0] < 0.05
    assert wait_for(lambda: path.health().state.value == "ok" and all(d > 0.5 for d in path.last_duty[1:]))
    assert path.health().stale_events >= 1 and path.health().losses == 0
