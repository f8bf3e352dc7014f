"""Force -> ERM mapping, and the hand path's haptics safety with the RH56 twin.

The HandPath tests drive the path with a GloveLink stand-in (a test double of
the glove link's interface); the real RH56 driver talks to the RH56 twin on a
pty. The end-to-end test with the glove twin is in test_hand_e2e.py.
"""

import threading
import time
from dataclasses import dataclass

import pytest
from hypothesis import given, strategies as st

from glovity.config import from_mapping
from glovity.devices.rh56.bus import HandBus, HandBusConfig
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.devices.rh56.twin import RH56Twin, VirtualObject
from glovity.errors import ConfigError
from glovity.paths.hand_path import HandPath, HandPathConfig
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


# -- the path, with a glove stand-in ----------------------------------------------


@dataclass(frozen=True)
class State:
    seq: int
    t_device_s: float
    t_host_s: float
    bend_deg: tuple
    thumb_bend_deg: float
    thumb_rot_deg: float
    pinch: float


class GloveStandIn:
    """Implements the GloveLink calls HandPath uses; records the duties sent."""

    def __init__(self):
        self.listeners = []
        self.sent = []
        self.last_t = None
        self.lock = threading.Lock()

    def add_listener(self, fn):
        self.listeners.append(fn)

    def send_haptics(self, duty):
        with self.lock:
            self.sent.append(tuple(duty))

    def is_stale(self, now_s=None, max_age_s=0.1):
        now = time.monotonic() if now_s is None else now_s
        return self.last_t is None or now - self.last_t > max_age_s

    def emit(self, seq, bend, pinch=0.0):
        t = time.monotonic()
        self.last_t = t
        s = State(seq, seq * 0.01, t, (bend,) * 4, bend * 0.5, 0.0, pinch)
        for fn in self.listeners:
            fn(s)


def wait_for(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred():
        time.sleep(0.01)
    return pred()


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
        with path:
            yield twin, glove, path
        hand.close()


def feed(glove, bend, n, pinch=0.0, period_s=0.01):
    for k in range(n):
        glove.emit(k, bend, pinch)
        time.sleep(period_s)


def test_squeezing_the_object_vibrates_the_fingers_that_touch_it(rig):
    twin, glove, path = rig
    feed(glove, 90.0, 150)  # full fist for 1.5 s: the fingers close on the cylinder
    duty = path.last_duty
    assert max(twin.forces_g()[:4]) > 0
    assert all(d > 0.5 for d in duty[1:])  # index, middle, ring, little squeeze the cylinder
    assert twin.angles()[0] == 600


def test_open_hand_in_free_air_keeps_the_erms_off(rig):
    twin, glove, path = rig
    feed(glove, 0.0, 50)
    assert path.last_duty == OFF
    assert glove.sent and all(d == OFF for d in glove.sent)


def test_a_stale_glove_turns_the_erms_off(rig):
    twin, glove, path = rig
    feed(glove, 90.0, 150)
    assert path.last_duty != OFF
    # no more glove frames: within the stale budget the ERMs go off and stay off
    assert wait_for(lambda: path.last_duty == OFF, 1.0)
    assert twin.angle_set() == path.last_command  # the hand holds its last command


def test_losing_the_hand_turns_the_erms_off(rig):
    twin, glove, path = rig
    feed(glove, 90.0, 150)
    assert path.last_duty != OFF
    twin.drop_replies(10_000)
    stop = threading.Event()

    def keep_glove_alive():
        k = 0
        while not stop.is_set():
            glove.emit(k, 90.0)
            k += 1
            time.sleep(0.01)

    t = threading.Thread(target=keep_glove_alive)
    t.start()
    try:
        assert wait_for(lambda: path.bus.feedback().lost and path.last_duty == OFF, 2.0)
    finally:
        stop.set()
        t.join()


def test_stopping_the_path_sends_erms_off_last(rig):
    twin, glove, path = rig
    feed(glove, 90.0, 150)
    path.stop()
    assert glove.sent[-1] == OFF


def test_hand_fault_holds_the_last_safe_command_while_the_glove_keeps_closing(rig):
    twin, glove, path = rig
    feed(glove, 30.0, 60)
    twin.inject_error(3, 0x01)  # index stall
    assert wait_for(lambda: path.bus.feedback().holding, 1.0)
    held = twin.angle_set()
    feed(glove, 90.0, 40)
    assert twin.angle_set() == held
    assert "stall" in path.status()["fault"]


def test_full_pinch_from_the_glove_puts_the_hand_twin_exactly_in_the_pinch_pose(rig):
    twin, glove, path = rig
    twin.set_object(None)
    feed(glove, 20.0, 150, pinch=1.0)  # fingers only lightly bent, but the Hall says tips touch
    pose = load_profile("rh56_right").pinch_pose
    assert wait_for(
        lambda: (
            tuple(round(a) for a in twin.angles()[3:]) == (pose["index"], pose["thumb_bend"], pose["thumb_rotation"])
        ),
        2.0,
    )
    assert twin.angle_set()[3:] == (pose["index"], pose["thumb_bend"], pose["thumb_rotation"])
