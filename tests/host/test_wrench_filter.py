"""Dynamic time-window filter: step response, noise reduction and the window rule as documented."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from glovity.config import from_mapping
from glovity.errors import ConfigError
from glovity.paths.wrench_filter import DynamicWindowFilter, WrenchFilterConfig

RATE_HZ = 100.0
DT = 1.0 / RATE_HZ
CFG = WrenchFilterConfig(
    short_window_s=0.03, long_window_s=0.3, change_threshold_force_n=1.5, change_threshold_torque_nm=0.15
)


def run(filt, xs, t0=0.0):
    return np.array([filt.update(x, t0 + k * DT) for k, x in enumerate(xs)])


@given(st.floats(1.6, 100), st.integers(0, 5), st.sampled_from([1, -1]))
def test_large_step_settles_within_the_short_window(size, axis, sgn):
    """A step bigger than the change threshold is fully through after short_window_s."""
    step = np.zeros(6)
    step[axis] = sgn * size * (1.0 if axis < 3 else 0.1)  # >= 1.6 N or 0.16 N*m: above the threshold
    xs = [np.zeros(6)] * 60 + [step] * 40  # 60 samples at rest (long window full), then the step
    y = run(DynamicWindowFilter(CFG), xs)
    k_step = 60
    k_settled = k_step + int(np.ceil(CFG.short_window_s * RATE_HZ - 1e-9))
    assert np.allclose(y[k_settled:], step)
    # and it has started moving at the first sample after the step
    assert abs(y[k_step][axis]) > 0


def test_small_step_is_averaged_over_the_long_window():
    """A step below the threshold is treated as sustained force: it takes long_window_s."""
    step = np.array([1.0, 0, 0, 0, 0, 0])  # 1 N < 1.5 N threshold
    y = run(DynamicWindowFilter(CFG), [np.zeros(6)] * 60 + [step] * 60)
    n_long = int(round(CFG.long_window_s * RATE_HZ))
    # halfway through the long window it is about half way, and done after the long window
    assert y[60 + n_long // 2 - 1][0] == pytest.approx(0.5, abs=0.05)
    assert np.allclose(y[60 + n_long :], step)
    assert not np.allclose(y[60 + n_long - 2], step)


def test_noise_under_sustained_force_is_reduced_by_the_long_window():
    rng = np.random.default_rng(1)
    sigma = 0.2  # N, well below the 1.5 N change threshold
    level = np.array([5.0, -3.0, 10.0, 0.2, 0.0, -0.1])
    noise = rng.normal(0, 1, (600, 6)) * np.array([sigma] * 3 + [sigma / 10] * 3)
    xs = level + noise
    f = DynamicWindowFilter(CFG)
    f.update(level, -DT)  # already at the level: the window can grow
    y = run(f, xs)
    steady = y[100:]
    n_long = CFG.long_window_s * RATE_HZ
    ratio = steady.std(axis=0) / noise[100:].std(axis=0)
    # an N-sample mean reduces white noise by sqrt(N) (0.18 for N = 30); allow margin
    assert np.all(ratio < 2.0 / np.sqrt(n_long)), ratio
    assert np.allclose(steady.mean(axis=0), level, atol=3 * sigma / np.sqrt(n_long))


def test_window_grows_from_short_to_long_after_a_change():
    f = DynamicWindowFilter(CFG)
    windows = []
    for k in range(50):
        f.update([10.0 if k >= 5 else 0.0, 0, 0, 0, 0, 0], k * DT)
        windows.append(f.window_s)
    assert windows[5] == pytest.approx(CFG.short_window_s)
    # the change is re-detected until the output is within the threshold (k = 7 here); from then
    # on the window grows by the elapsed time, then stops at the long window
    assert f.changes == 3
    assert windows[7 + 6] == pytest.approx(6 * DT)
    assert windows[7 + 12] == pytest.approx(12 * DT)
    assert windows[-1] == pytest.approx(CFG.long_window_s)


def test_time_going_backwards_restarts_the_filter():
    f = DynamicWindowFilter(CFG)
    run(f, [np.ones(6)] * 20)
    y = f.update(np.full(6, 7.0), 0.0)  # earlier than the last sample
    assert y == pytest.approx(np.full(6, 7.0))


def test_reset_forgets_history_and_disabled_filter_passes_through():
    f = DynamicWindowFilter(CFG)
    run(f, [np.ones(6)] * 20)
    f.reset()
    assert f.update(np.zeros(6), 1.0) == pytest.approx(np.zeros(6))
    off = DynamicWindowFilter(WrenchFilterConfig(enabled=False))
    assert off.update([1, 2, 3, 4, 5, 6], 0.0) == pytest.approx([1, 2, 3, 4, 5, 6])
    assert off.update([9, 2, 3, 4, 5, 6], 0.01) == pytest.approx([9, 2, 3, 4, 5, 6])


def test_output_is_always_within_the_range_of_the_window_inputs():
    rng = np.random.default_rng(3)
    xs = rng.normal(0, 5, (300, 6))
    y = run(DynamicWindowFilter(CFG), xs)
    assert np.all(y <= xs.max(axis=0) + 1e-12) and np.all(y >= xs.min(axis=0) - 1e-12)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="long_window_s"):
        from_mapping(WrenchFilterConfig, {"short_window_s": 0.5, "long_window_s": 0.1})
    with pytest.raises(ConfigError, match="change_threshold_force_n"):
        from_mapping(WrenchFilterConfig, {"change_threshold_force_n": 0})


def reference_filter(cfg, samples):
    """The documented definition, computed naively from the whole history."""
    out, t_c, y_prev = [], None, None
    thr = [cfg.change_threshold_force_n] * 3 + [cfg.change_threshold_torque_nm] * 3
    for k, (t, x) in enumerate(samples):
        if y_prev is None or any(abs(x[a] - y_prev[a]) > thr[a] for a in range(6)):
            t_c = t
        w = min(cfg.long_window_s, max(cfg.short_window_s, t - t_c))
        inside = [xm for tm, xm in samples[: k + 1] if t - w < tm <= t]
        y = [sum(v[a] for v in inside) / len(inside) for a in range(6)]
        out.append(y)
        y_prev = y
    return out


@given(
    st.lists(st.tuples(st.floats(0.001, 0.05), st.tuples(*[st.floats(-20, 20)] * 6)), min_size=1, max_size=80),
    st.integers(1, 7),
)
def test_filter_matches_the_documented_definition(steps, rebase_every):
    t, samples = 0.0, []
    for dt, x in steps:
        t += dt
        samples.append((t, x))
    f = DynamicWindowFilter(CFG)
    f.REBASE_EVERY = rebase_every  # exercise the prefix-sum re-anchoring too
    got = [f.update(x, ts) for ts, x in samples]
    assert np.allclose(got, reference_filter(CFG, samples), atol=1e-9)
