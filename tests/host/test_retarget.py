"""Retargeting properties: range, monotonicity, exact pinch pose, continuity, calibration files."""

import json
import math
from dataclasses import dataclass

import pytest
from hypothesis import given, strategies as st

from glovity import storage
from glovity.config import from_mapping
from glovity.errors import ConfigError
from glovity.paths.retarget import (
    FINGERS,
    CalibrationCapture,
    HandInputs,
    HandProfile,
    LowPass,
    RetargetCalibration,
    Retargeter,
    load_calibration,
    load_profile,
    map_linear,
    pinch_weight,
    retarget,
    save_calibration,
)

PROFILES = [load_profile("rh56_right"), load_profile("rh56_left")]


@dataclass
class State:  # the GloveState fields the retargeter reads
    bend_deg: tuple
    thumb_bend_deg: float
    thumb_rot_deg: float
    pinch: float
    t_device_s: float = 0.0


angle = st.floats(-720, 720, allow_nan=False)
level = st.floats(0.0, 1.0)


@st.composite
def calibrations(draw):
    opens = [draw(st.floats(-30, 30)) for _ in range(4)]
    fists = [o + draw(st.floats(10, 150)) for o in opens]
    tb0 = draw(st.floats(-20, 20))
    tr0 = draw(st.floats(-40, 40))
    start = draw(st.floats(0.0, 0.9))
    full = draw(st.floats(start + 0.05, 1.0))
    return RetargetCalibration(
        glove_id=draw(st.text(min_size=1, max_size=20)),
        open_bend_deg=tuple(opens),
        fist_bend_deg=tuple(fists),
        thumb_bend_open_deg=tb0,
        thumb_bend_closed_deg=tb0 + draw(st.floats(10, 90)),
        thumb_rot_open_deg=tr0,
        thumb_rot_opposed_deg=tr0 + draw(st.sampled_from([-1, 1])) * draw(st.floats(10, 90)),
        pinch_start=start,
        pinch_full=full,
    )


@st.composite
def inputs(draw):
    return HandInputs(tuple(draw(angle) for _ in range(4)), draw(angle), draw(angle), draw(level))


@given(cal=calibrations(), inp=inputs(), profile=st.sampled_from(PROFILES))
def test_outputs_are_always_within_0_and_1000_and_the_dof_range(cal, inp, profile):
    out = retarget(inp, cal, profile)
    assert len(out) == len(profile.dofs)
    for v, d in zip(out, profile.dofs):
        assert 0 <= d.range[0] <= v <= d.range[1] <= 1000


@given(cal=calibrations(), bends=st.lists(st.floats(-1e6, 1e6), min_size=6, max_size=6), pinch=st.floats(-5, 5))
def test_smoothed_integer_outputs_stay_in_range_even_for_wild_sensor_values(cal, bends, pinch):
    r = Retargeter(PROFILES[0], cal)
    for _k, t in enumerate((0.0, 0.01, 0.02)):
        out = r.update(State(tuple(bends[:4]), bends[4], bends[5], pinch, t))
        assert all(isinstance(v, int) and 0 <= v <= 1000 for v in out)


def test_nan_from_a_broken_sensor_never_closes_the_hand():
    out = retarget(HandInputs((math.nan,) * 4, math.nan, math.nan, 0.0), RetargetCalibration(), PROFILES[0])
    assert out == (1000.0,) * 6


@given(cal=calibrations(), inp=inputs(), finger=st.integers(0, 3), extra=st.floats(0, 200))
def test_output_is_monotone_in_each_finger_bend(cal, inp, finger, extra):
    profile = PROFILES[0]
    more = list(inp.bend_deg)
    more[finger] += extra
    a = retarget(inp, cal, profile)
    b = retarget(HandInputs(tuple(more), inp.thumb_bend_deg, inp.thumb_rot_deg, inp.pinch), cal, profile)
    for i, d in enumerate(profile.dofs):
        if d.source == FINGERS[finger]:
            assert b[i] <= a[i] + 1e-9  # more bend: more closed (RH56: lower value)
        else:
            assert b[i] == a[i]


@given(cal=calibrations(), inp=inputs(), profile=st.sampled_from(PROFILES))
def test_pinch_level_1_gives_exactly_the_pinch_pose(cal, inp, profile):
    full = HandInputs(inp.bend_deg, inp.thumb_bend_deg, inp.thumb_rot_deg, 1.0)
    out = retarget(full, cal, profile)
    base = map_linear(full, cal, profile)
    for i, d in enumerate(profile.dofs):
        if d.name in profile.pinch_pose:
            assert out[i] == profile.pinch_pose[d.name]
        else:
            assert out[i] == base[i]
    assert set(profile.pinch_pose) == {"index", "thumb_bend", "thumb_rotation"}


@given(
    cal=calibrations(),
    inp=inputs(),
    which=st.sampled_from(["start", "full"]),
    offset=st.floats(-0.02, 0.02),
    eps=st.floats(1e-6, 1e-3),
)
def test_output_is_continuous_across_the_pinch_thresholds(cal, inp, which, offset, eps):
    p = (cal.pinch_start if which == "start" else cal.pinch_full) + offset
    lo = HandInputs(inp.bend_deg, inp.thumb_bend_deg, inp.thumb_rot_deg, p)
    hi = HandInputs(inp.bend_deg, inp.thumb_bend_deg, inp.thumb_rot_deg, p + eps)
    a, b = retarget(lo, cal, PROFILES[0]), retarget(hi, cal, PROFILES[0])
    bound = 1000.0 * eps / (cal.pinch_full - cal.pinch_start) + 1e-6  # Lipschitz in the pinch level
    assert all(abs(x - y) <= bound for x, y in zip(a, b))


@given(cal=calibrations(), p=level)
def test_pinch_weight_is_zero_below_start_and_one_from_full(cal, p):
    w = pinch_weight(p, cal)
    assert 0.0 <= w <= 1.0
    if p <= cal.pinch_start:
        assert w == 0.0
    if p >= cal.pinch_full:
        assert w == 1.0


@given(cal=calibrations())
def test_calibration_round_trips_through_its_file(cal):
    path = save_calibration(cal)
    assert path == storage.calibration_path("glove-retarget", cal.glove_id)
    assert json.loads(path.read_text())["glove_id"] == cal.glove_id
    assert load_calibration(cal.glove_id) == cal


def test_missing_calibration_is_none_and_a_broken_file_names_the_fix():
    assert load_calibration("never-calibrated") is None
    path = storage.calibration_path("glove-retarget", "g1")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('{"glove_id": "g1", "fist_bend_deg": [0, 0, 0, 0]}')
    with pytest.raises(ConfigError, match=r"fist_bend_deg.*glovity glove calibrate"):
        load_calibration("g1")


def test_lowpass_cutoff_gives_63_percent_of_a_step_after_one_time_constant():
    lp = LowPass(cutoff_hz=10.0)
    dt = 0.001
    lp.update([0.0], 0.0)
    tau = 1.0 / (2 * math.pi * 10.0)
    y = None
    for k in range(1, round(tau / dt) + 1):
        y = lp.update([1.0], k * dt)[0]
    assert y == pytest.approx(1 - math.exp(-1), abs=0.02)


def test_lowpass_restarts_after_a_gap_instead_of_sliding_slowly():
    lp = LowPass(cutoff_hz=10.0, reset_gap_s=0.25)
    lp.update([0.0], 0.0)
    assert lp.update([1.0], 1.0) == (1.0,)


def test_retargeter_converges_to_the_exact_pinch_pose_when_pinch_is_held():
    r = Retargeter(PROFILES[0], RetargetCalibration())
    out = None
    for k in range(100):  # 1 s at 100 Hz
        out = r.update(State((10, 20, 30, 40), 5.0, 5.0, 1.0, k * 0.01))
    pose = PROFILES[0].pinch_pose
    assert out[3] == pose["index"] and out[4] == pose["thumb_bend"] and out[5] == pose["thumb_rotation"]


def test_hand_profiles_are_data_and_invalid_ones_name_the_field():
    data = json.loads(
        json.dumps(
            {
                "name": "x",
                "dofs": [{"name": "index", "source": "index", "range": [0, 1000], "direction": -1}],
                "pinch_pose": {"thumb": 500},
            }
        )
    )
    with pytest.raises(ConfigError, match="pinch_pose.thumb"):
        from_mapping(HandProfile, data)
    data["pinch_pose"] = {"index": 1200}
    with pytest.raises(ConfigError, match="pinch_pose.index"):
        from_mapping(HandProfile, data)
    data["pinch_pose"] = {}
    data["dofs"][0]["source"] = "pinky"
    with pytest.raises(ConfigError, match="source"):
        from_mapping(HandProfile, data)
    with pytest.raises(ConfigError, match="rh56_right"):
        load_profile("no_such_hand")


def test_dof_order_of_the_rh56_profiles_is_the_register_order():
    from glovity.devices.rh56.codec import DOF_NAMES

    for p in PROFILES:
        assert p.dof_names == DOF_NAMES


def _feed(cap, step, bends, tb, tr, pinch, n=5):
    for _ in range(n):
        cap.add(step, State(bends, tb, tr, pinch))


def test_guided_capture_turns_the_five_steps_into_a_calibration():
    cap = CalibrationCapture()
    _feed(cap, "open", (2, 3, 4, 5), 1.0, -2.0, 0.05)
    _feed(cap, "fist", (92, 93, 94, 95), 10.0, 0.0, 0.1)
    _feed(cap, "thumb_flexed", (5, 5, 5, 5), 48.0, 5.0, 0.1)
    _feed(cap, "thumb_opposed", (5, 5, 5, 5), 20.0, 55.0, 0.2)
    _feed(cap, "pinch", (40, 10, 10, 10), 30.0, 40.0, 0.95)
    cal = cap.result("glove-7")
    assert cal.glove_id == "glove-7"
    assert cal.open_bend_deg == (2, 3, 4, 5) and cal.fist_bend_deg == (92, 93, 94, 95)
    assert (cal.thumb_bend_open_deg, cal.thumb_bend_closed_deg) == (1.0, 48.0)
    assert (cal.thumb_rot_open_deg, cal.thumb_rot_opposed_deg) == (-2.0, 55.0)
    assert cal.pinch_full == 0.95 and cal.pinch_start == pytest.approx(0.05 + 0.25 * 0.9)
    assert load_calibration("glove-7") is None  # capturing alone does not save


def test_guided_capture_refuses_a_pinch_the_hall_sensor_did_not_see():
    cap = CalibrationCapture()
    _feed(cap, "open", (2, 3, 4, 5), 1.0, -2.0, 0.05)
    _feed(cap, "fist", (92, 93, 94, 95), 10.0, 0.0, 0.1)
    _feed(cap, "thumb_flexed", (5, 5, 5, 5), 48.0, 5.0, 0.1)
    _feed(cap, "thumb_opposed", (5, 5, 5, 5), 20.0, 55.0, 0.2)
    _feed(cap, "pinch", (40, 10, 10, 10), 30.0, 40.0, 0.08)
    with pytest.raises(ConfigError, match="pinch step.*Hall"):
        cap.result("g")
    cap2 = CalibrationCapture()
    with pytest.raises(ConfigError, match="'open' captured no glove frames"):
        cap2.result("g")


def test_a_thumb_rotation_that_did_not_move_is_refused_unless_skipped():
    cap = CalibrationCapture()
    _feed(cap, "open", (2, 3, 4, 5), 1.0, -2.0, 0.05)
    _feed(cap, "fist", (92, 93, 94, 95), 10.0, -2.5, 0.1)
    _feed(cap, "thumb_flexed", (5, 5, 5, 5), 48.0, -3.0, 0.1)
    _feed(cap, "thumb_opposed", (5, 5, 5, 5), 20.0, -3.5, 0.2)
    _feed(cap, "pinch", (40, 10, 10, 10), 30.0, -4.0, 1.0)
    with pytest.raises(ConfigError, match="thumb_opposed step"):
        cap.result("g")
    cal = cap.result("g", thumb_rotation=False)
    default = RetargetCalibration()
    assert (cal.thumb_rot_open_deg, cal.thumb_rot_opposed_deg) == (
        default.thumb_rot_open_deg,
        default.thumb_rot_opposed_deg,
    )
    assert cal.pinch_full == 1.0
