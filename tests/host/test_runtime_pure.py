"""The pure halves of the paths (paths/: no threads, no I/O, no clocks) and the runtime's bookkeeping
(safety episodes, the path meter), property-tested."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from glovity.devices.health import LinkState
from glovity.paths.hand_path import HandPathConfig, haptics_duty
from glovity.paths.haptics import OFF, rh56_forces_to_erm
from glovity.paths.stale import is_stale
from glovity.paths.tare import TareError, bias_tare, compensate
from glovity.paths.wrench_filter import DynamicWindowFilter, WrenchFilterConfig
from glovity.paths.wrench_map import WrenchMapper, load_map_config
from glovity.paths.wrench_path import WrenchPipeline, safe_reasons
from glovity.runtime.clock import PathMeter
from glovity.runtime.safety import POLICIES, PathSafety

finite = st.floats(-1e6, 1e6, allow_nan=False)
force = st.floats(-2000.0, 4000.0, allow_nan=False)
forces6 = st.lists(force, min_size=6, max_size=6)
wrench6 = st.lists(st.floats(-20.0, 20.0, allow_nan=False), min_size=6, max_size=6)  # within the FT300's range


@given(finite, st.floats(0.0, 100.0), st.floats(0.001, 10.0))
def test_stale_exactly_when_older_than_the_budget_or_from_the_future(t_last, age, budget):
    t_now = t_last + age
    assert is_stale(t_last, t_now, budget) == (t_now - t_last > budget)
    assert is_stale(None, t_last, budget)
    assert is_stale(t_last + 2.0, t_last, budget)  # a stamp from the future is a clock error


@given(forces6, st.floats(0.0, 0.5), st.booleans(), st.booleans())
def test_haptics_duty_is_the_mapping_only_when_every_input_is_fresh_and_ok(forces, age, hand_ok, glove_fresh):
    cfg = HandPathConfig()
    duty, why = haptics_duty(10.0 + age, forces, 10.0, cfg, hand_ok, glove_fresh)
    fresh = age <= cfg.hand_stale_s
    if hand_ok and glove_fresh and fresh:
        assert why == "" and duty == rh56_forces_to_erm(forces, cfg.haptics)
    else:
        assert duty == OFF and why
    assert all(0.0 <= d <= 1.0 for d in duty)


def test_haptics_duty_is_off_without_a_force_reading():
    assert haptics_duty(1.0, None, None, HandPathConfig()) == (OFF, "no RH56 force reading for 0.2 s")


STATES = st.sampled_from([None, *LinkState])


@given(STATES, STATES, st.floats(0.0, 0.2), st.booleans())
def test_wrench_safe_reasons_name_each_device_that_is_not_ok_and_a_stale_stream(ft, fa, age, have_sample):
    last = 5.0 if have_sample else None
    out = safe_reasons(5.0 + age, last, 0.05, ft, "ft msg", fa, "fa msg")
    devices = [d for d, _ in out]
    ft_bad = ft is not None and ft not in (LinkState.OK, LinkState.CONNECTING)
    stale = have_sample and age > 0.05
    assert ("ft300" in devices) == (ft_bad or stale)
    assert devices.count("ft300") <= 1  # the health's reason, or the staleness: one line
    assert ("forearm" in devices) == (fa is not None and fa is not LinkState.OK)
    assert (out == []) == (not ft_bad and not stale and (fa is None or fa is LinkState.OK))


@pytest.fixture(scope="module")
def mapper():
    return WrenchMapper(load_map_config())


@settings(max_examples=50)
@given(wrench6)
def test_the_pipeline_without_tare_or_filter_is_the_mapping(mapper, w):
    comp, filt, target = WrenchPipeline(mapper).step(w, 1.0, (0, 0, -9.80665))
    assert np.array_equal(comp, np.asarray(w, float)) and np.array_equal(filt, comp)
    assert np.allclose(target, mapper.map(w))


@settings(max_examples=50)
@given(wrench6, wrench6)
def test_a_bias_tare_at_rest_compensates_the_rest_reading_to_zero_and_keeps_the_contact(mapper, bias, contact):
    rest = [np.asarray(bias) + 0.01 * k for k in (-1, 0, 1)]
    tare = bias_tare(rest, "TWN-1")
    assert tare.mass_kg == 0.0 and np.allclose(tare.bias, bias)
    g = (0.0, 0.0, -9.80665)
    assert np.allclose(compensate(bias, g, tare), 0.0, atol=1e-9)
    pipe = WrenchPipeline(mapper, None, tare)
    comp, _, target = pipe.step(np.asarray(bias) + contact, 0.0, g)
    assert np.allclose(comp, contact, atol=1e-9) and np.allclose(target, mapper.map(contact))


def test_a_bias_tare_needs_readings():
    with pytest.raises(TareError, match="no reading"):
        bias_tare(np.zeros((0, 6)))


def test_the_pipeline_filter_restarts_on_reset(mapper):
    pipe = WrenchPipeline(mapper, DynamicWindowFilter(WrenchFilterConfig()))
    for k in range(30):
        pipe.step((1.0, 0, 0, 0, 0, 0), 0.01 * k, (0, 0, -9.8))
    pipe.reset()
    _, filt, _ = pipe.step((3.0, 0, 0, 0, 0, 0), 0.5, (0, 0, -9.8))
    assert filt[0] == pytest.approx(3.0)  # the first sample after a reset is its own mean


@given(st.lists(st.tuples(st.floats(0.0, 0.2), st.floats(0.0, 0.2), st.floats(0.0, 0.5)), min_size=1, max_size=8))
def test_safety_episodes_one_event_each_with_its_fault_to_safe_time(episodes):
    s = PathSafety(POLICIES["wrench"])
    t = 100.0
    for lag, act, hold in episodes:
        t_fault = t
        ev = s.enter([("ft300", "stale")], t_fault, t_fault + lag)
        assert ev is not None and s.safe
        assert s.enter([("ft300", "again")], t_fault, t_fault + lag) is None  # one episode, not two
        s.acted(t_fault + lag + act, "confirmed")
        assert ev["fault_to_safe_ms"] == pytest.approx(1000 * (lag + act), abs=1e-3)
        assert s.leave(t_fault + lag + act + hold) and not s.safe
        t += lag + act + hold + 1.0
    snap = s.snapshot()
    assert snap["episodes"] == snap["resumes"] == len(episodes)
    assert snap["fault_to_safe_ms_max"] == pytest.approx(max(1000 * (a + b) for a, b, _ in episodes), abs=1e-3)


def test_a_device_that_fails_during_an_episode_is_named_in_it():
    """Regression (fault test at load 5-11): the hand path, already safe for a stale glove, was not on record
    as safe for the RH56 that failed meanwhile; one episode, every device it was safe for."""
    s = PathSafety(POLICIES["hand"])
    ev = s.enter([("glove", "glove stale")], 1.0, 1.01)
    assert s.enter([("glove", "glove stale"), ("rh56", "RH56 lost")], 1.05, 1.05) is None
    assert ev["devices"] == ["glove", "rh56"] and "RH56 lost" in ev["reason"]
    assert ev["t_safe_s"] == 1.01 and s.snapshot()["episodes"] == 1


def test_a_failed_safe_action_is_counted_and_named_never_marked_done():
    s = PathSafety(POLICIES["haptics"])
    ev = s.enter([("glove", "stale")], 1.0, 1.01)
    s.action_failed("glove on /dev/x: the ERM all-off could not be sent")
    assert ev["action"].startswith("failed: glove on /dev/x") and ev["fault_to_safe_ms"] is None
    assert s.snapshot()["action_failures"] == 1


def test_the_meter_gives_rates_and_percentiles_of_arrival_to_command_bytes():
    m = PathMeter("t")
    for k in range(200):
        t = 10.0 + 0.01 * k
        m.note_input(t)
        m.note_output(t, t + (0.001 if k % 100 else 0.010))
    snap = m.snapshot(12.0)
    assert snap["rate_hz"] == pytest.approx(100.0, rel=0.01) and snap["input_hz"] == pytest.approx(100.0, rel=0.01)
    assert snap["latency_p50_ms"] == pytest.approx(1.0) and snap["latency_max_ms"] == pytest.approx(10.0)
    assert snap["outputs"] == snap["inputs"] == 200 and math.isfinite(snap["latency_p99_ms"])


def test_the_meters_rate_counts_only_the_last_window_and_is_zero_after_a_silence():
    m = PathMeter("t", rate_window_s=2.0)
    for k in range(1000):  # 10 s at 100 Hz, then 2 s at 50 Hz
        m.note_output(None, 0.01 * k)
    for k in range(1, 101):
        m.note_output(None, 10.0 + 0.02 * k)
    assert m.snapshot(12.0)["rate_hz"] == pytest.approx(50.0, rel=0.02)
    assert m.snapshot(20.0)["rate_hz"] == 0.0
