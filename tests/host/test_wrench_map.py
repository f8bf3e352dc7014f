"""Eq. 1-2 wrench -> servo mapping against an independent implementation written here."""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from glovity.config import from_mapping, to_mapping
from glovity.errors import ConfigError
from glovity.paths.wrench_map import DEFAULT_SIGN, WrenchMapConfig, WrenchMapper, load_map_config, rpy_to_matrix

finite = dict(allow_nan=False, allow_infinity=False)
force = st.floats(-80, 80, **finite)
torque = st.floats(-8, 8, **finite)
wrenches = st.tuples(force, force, force, torque, torque, torque)
sign = st.sampled_from([-1.0, 0.0, 1.0])


@st.composite
def configs(draw, wide=False):
    init = [draw(st.floats(60, 300, **finite)) for _ in range(4)]
    if wide:  # the widest allowed range, symmetric about neutral (clamping is then an odd function)
        lo, hi = [90.0] * 4, [270.0] * 4
        init = [180.0] * 4
    else:
        lo = [i - draw(st.floats(0, 60, **finite)) for i in init]
        hi = [i + draw(st.floats(0.5, 60, **finite)) for i in init]
    return WrenchMapConfig(
        kappa_fy_deg_per_n=draw(st.floats(-3, 3, **finite)),
        kappa_fx_deg_per_n=draw(st.floats(-3, 3, **finite)),
        kappa_fz_deg_per_n=draw(st.floats(-3, 3, **finite)),
        kappa_tz_deg_per_nm=draw(st.floats(-30, 30, **finite)),
        sign_matrix=tuple(tuple(draw(sign) for _ in range(4)) for _ in range(4)),
        sigma=tuple(tuple(draw(sign) for _ in range(2)) for _ in range(4)),
        kappa_r_per_m=draw(st.floats(0, 20, **finite)),
        delta_m=draw(st.floats(-0.2, 0.2, **finite)),
        c_min=draw(st.floats(0, 1, **finite)),
        c_max=draw(st.one_of(st.none(), st.floats(1, 10, **finite))),
        ratio_force_threshold_n=draw(st.floats(0.01, 5, **finite)),
        weighting=draw(st.sampled_from(["proportional", "none"])),
        theta_init_deg=tuple(init),
        safe_min_deg=tuple(lo),
        safe_max_deg=tuple(hi),
        ft_to_hand_rpy_deg=tuple(draw(st.floats(-180, 180, **finite)) for _ in range(3)),
    )


def reference_theta(cfg: WrenchMapConfig, wrench_ft):
    """Eq. 1-2 written out term by term from the issue text, in plain Python."""
    # FT frame -> hand frame, by the roll-pitch-yaw convention R = Rz(yaw) Ry(pitch) Rx(roll)
    r, p, y = (math.radians(a) for a in cfg.ft_to_hand_rpy_deg)
    R = [
        [
            math.cos(y) * math.cos(p),
            math.cos(y) * math.sin(p) * math.sin(r) - math.sin(y) * math.cos(r),
            math.cos(y) * math.sin(p) * math.cos(r) + math.sin(y) * math.sin(r),
        ],
        [
            math.sin(y) * math.cos(p),
            math.sin(y) * math.sin(p) * math.sin(r) + math.cos(y) * math.cos(r),
            math.sin(y) * math.sin(p) * math.cos(r) - math.cos(y) * math.sin(r),
        ],
        [-math.sin(p), math.cos(p) * math.sin(r), math.cos(p) * math.cos(r)],
    ]
    f = [sum(R[a][b] * wrench_ft[b] for b in range(3)) for a in range(3)]
    t = [sum(R[a][b] * wrench_ft[3 + b] for b in range(3)) for a in range(3)]
    fx, fy, fz = f
    tx, ty, tz = t
    value = {"fy": fy, "fx": fx, "fz": fz, "tz": tz}
    kappa = {
        "fy": cfg.kappa_fy_deg_per_n,
        "fx": cfg.kappa_fx_deg_per_n,
        "fz": cfg.kappa_fz_deg_per_n,
        "tz": cfg.kappa_tz_deg_per_nm,
    }
    order = ["fy", "fx", "fz", "tz"]
    total = sum(abs(kappa[k] * value[k]) for k in order)
    if cfg.weighting == "none":
        w = {k: 1.0 for k in order}
    else:
        w = {k: (abs(kappa[k] * value[k]) / total if total else 0.0) for k in order}
    out = []
    for i in range(4):
        theta = cfg.theta_init_deg[i]
        for col, j in enumerate(order):
            c = 1.0
            if j == "fy" and abs(fy) >= cfg.ratio_force_threshold_n:
                c = max(cfg.c_min, 1 + cfg.sigma[i][0] * cfg.kappa_r_per_m * (tx / fy + cfg.delta_m))
            if j == "fx" and abs(fx) >= cfg.ratio_force_threshold_n:
                c = max(cfg.c_min, 1 + cfg.sigma[i][1] * cfg.kappa_r_per_m * (ty / fx + cfg.delta_m))
            if cfg.c_max is not None:
                c = min(cfg.c_max, c)  # our upper bound; None is the paper's form
            theta += w[j] * kappa[j] * cfg.sign_matrix[i][col] * c * value[j]
        out.append(min(cfg.safe_max_deg[i], max(cfg.safe_min_deg[i], theta)))
    return out


@given(configs(), wrenches)
def test_mapping_matches_the_independent_implementation_of_eq_1_2(cfg, wrench):
    got = WrenchMapper(cfg).map(wrench)
    want = reference_theta(cfg, wrench)
    assert got == pytest.approx(want, abs=1e-7)


@given(configs())
def test_zero_wrench_gives_theta_init(cfg):
    assert WrenchMapper(cfg).map([0.0] * 6) == pytest.approx(cfg.theta_init_deg)


@given(configs(wide=True), st.integers(0, 3), st.floats(-20, 20, **finite))
def test_negating_a_single_base_component_mirrors_the_servo_offsets(cfg, which, value):
    """Hand-frame wrench with one base component (fy, fx, fz or tz) only."""
    m = WrenchMapper(cfg)
    index = [1, 0, 2, 5][which]
    w = np.zeros(6)
    w[index] = value
    plus = m.map_hand(w) - cfg.theta_init_deg
    minus = m.map_hand(-w) - cfg.theta_init_deg
    assert minus == pytest.approx(-plus, abs=1e-9)


@given(configs(wide=True), wrenches)
def test_negating_the_whole_wrench_mirrors_the_offsets(cfg, wrench):
    # r = tau/f is unchanged and so are the weights and coefficients
    m = WrenchMapper(cfg)
    off = m.offsets_deg(np.array(wrench))
    assert m.offsets_deg(-np.array(wrench)) == pytest.approx(-off, abs=1e-9)


@given(configs(), st.tuples(*[st.floats(-1e6, 1e6, **finite)] * 6))
def test_outputs_never_leave_the_safe_range(cfg, wrench):
    theta = WrenchMapper(cfg).map(wrench)
    assert np.all(theta >= np.array(cfg.safe_min_deg)) and np.all(theta <= np.array(cfg.safe_max_deg))


def test_nan_input_commands_the_neutral_not_nan():
    m = WrenchMapper()
    theta = m.map([float("nan"), 1, 2, 0, 0, 0])
    assert np.all(np.isfinite(theta))


def test_below_the_force_threshold_the_coefficient_is_one():
    cfg = WrenchMapConfig(ratio_force_threshold_n=1.0, kappa_r_per_m=10.0, weighting="none", c_max=None)
    m = WrenchMapper(cfg)
    # |fy| = 0.5 N < 1 N with a big tau_x: the ratio would be 10 m, but c must stay 1
    assert m.coefficients([0, 0.5, 0, 5.0, 0, 0])[:, 0] == pytest.approx([1, 1, 1, 1])
    # above the threshold the ratio applies: c = 1 + 10 * (1.0 / 2.0) = 6
    assert m.coefficients([0, 2.0, 0, 1.0, 0, 0])[:, 0] == pytest.approx([6, 6, 6, 6])
    # and c never goes below c_min
    assert m.coefficients([0, 2.0, 0, -10.0, 0, 0])[:, 0] == pytest.approx([cfg.c_min] * 4)


def test_c_max_bounds_the_coefficient_and_none_restores_the_papers_form():
    """Regression (issue 10): with the defaults, f_y = 0.5 N and tau_x = 1 N*m gave c = 11."""
    wrench = [0, 0.5, 0, 1.0, 0, 0]
    paper = WrenchMapper(WrenchMapConfig(c_max=None))
    assert paper.coefficients(wrench)[:, 0] == pytest.approx([11.0] * 4)  # 1 + 5 * (1 / 0.5)
    ours = WrenchMapper(WrenchMapConfig())
    assert ours.cfg.c_max == 2.0
    assert ours.coefficients(wrench)[:, 0] == pytest.approx([2.0] * 4)
    # below c_max nothing changes: c = 1 + 5 * (0.1 / 2) = 1.25
    assert ours.coefficients([0, 2.0, 0, 0.1, 0, 0])[:, 0] == pytest.approx([1.25] * 4)
    with pytest.raises(ConfigError, match="c_max: 0.5 is out of range"):
        from_mapping(WrenchMapConfig, {"c_max": 0.5})
    assert from_mapping(WrenchMapConfig, {"c_max": None}).c_max is None


def test_proportional_weights_are_shares_of_the_scaled_magnitudes():
    cfg = WrenchMapConfig(
        kappa_fy_deg_per_n=2.0, kappa_fx_deg_per_n=1.0, kappa_fz_deg_per_n=1.0, kappa_tz_deg_per_nm=10.0
    )
    w = WrenchMapper(cfg).weights([3.0, 1.0, 0.0, 0.0, 0.0, -0.1])  # fx=3, fy=1, tz=-0.1
    # scaled: fy 2, fx 3, fz 0, tz 1 -> total 6
    assert w == pytest.approx([2 / 6, 3 / 6, 0, 1 / 6])
    assert WrenchMapper(cfg).weights([0.0] * 6) == pytest.approx([0, 0, 0, 0])


def test_default_sign_matrix_columns_are_the_four_orthogonal_base_modes():
    s = np.array(DEFAULT_SIGN)
    gram = s.T @ s
    assert np.allclose(gram - np.diag(np.diag(gram)), 0)
    # f_z (forward-backward) and tau_z (rotation) use all four servos; f_y and f_x a pair each
    assert list(np.count_nonzero(s, axis=0)) == [2, 2, 4, 4]


def test_default_config_file_equals_the_dataclass_defaults_and_roundtrips():
    cfg = load_map_config()
    assert cfg == WrenchMapConfig()
    assert from_mapping(WrenchMapConfig, to_mapping(cfg)) == cfg


def test_rotation_moves_ft_x_force_to_the_hand_axis_it_maps_to():
    # a hand frame rotated 90 deg about z: FT +x is hand +y
    cfg = WrenchMapConfig(ft_to_hand_rpy_deg=(0.0, 0.0, 90.0))
    m = WrenchMapper(cfg)
    assert m.to_hand([1, 0, 0, 0, 0, 0]) == pytest.approx([0, 1, 0, 0, 0, 0], abs=1e-12)
    assert m.map([2, 0, 0, 0, 0, 0]) == pytest.approx(WrenchMapper().map([0, 2, 0, 0, 0, 0]))
    assert rpy_to_matrix((0, 0, 90)) @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-12)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("weighting", "linear", "weighting"),
        ("theta_init_deg", [100, 180, 180, 180], "theta_init_deg"),
        ("sign_matrix", [[1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "sign_matrix"),
        ("ratio_force_threshold_n", 0.0, "ratio_force_threshold_n"),
        ("ft_to_hand_matrix", [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "ft_to_hand_matrix"),
        ("kappa_fx_deg_per_n", "x", "kappa_fx_deg_per_n"),
        # safety settings have upper bounds: a typo cannot switch the clamp or the gains off
        ("safe_max_deg", [359, 225, 225, 225], r"servo 1 range \[135.0, 359.0\] is 224 deg wide"),
        ("kappa_fx_deg_per_n", 1e9, r"kappa_fx_deg_per_n: 1000000000.0 is out of range \(allowed: -50..50 deg/N\)"),
        ("kappa_tz_deg_per_nm", float("nan"), "kappa_tz_deg_per_nm: must be a finite number"),
        ("c_min", 2.0, r"c_min: 2.0 is out of range \(allowed: 0..1\)"),
    ],
)
def test_config_errors_name_the_field(field, value, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(WrenchMapConfig, {field: value})


def test_explicit_rotation_matrix_wins_over_rpy():
    cfg = from_mapping(
        WrenchMapConfig, {"ft_to_hand_rpy_deg": [0, 0, 90], "ft_to_hand_matrix": [[1, 0, 0], [0, -1, 0], [0, 0, -1]]}
    )
    assert WrenchMapper(cfg).to_hand([0, 1, 1, 0, 0, 0]) == pytest.approx([0, -1, -1, 0, 0, 0])


def test_with_servo_limits_replaces_neutral_and_range():
    cfg = WrenchMapConfig().with_servo_limits([100] * 4, [90] * 4, [110] * 4)
    assert WrenchMapper(cfg).map([500, 0, 0, 0, 0, 0]).max() <= 110
    with pytest.raises(ConfigError):
        WrenchMapConfig().with_servo_limits([100] * 4, [101] * 4, [110] * 4)


def test_cli_preview_prints_the_mapped_angles_for_a_config_file(tmp_path, capsys):
    import json

    from glovity.cli.main import main

    cfg = tmp_path / "map.json"
    cfg.write_text(json.dumps({"kappa_fy_deg_per_n": 2.0, "weighting": "none"}))
    assert main(["wrench", "preview", "--wrench", "0,5,0,0,0,0", "--config", str(cfg), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    want = WrenchMapper(from_mapping(WrenchMapConfig, {"kappa_fy_deg_per_n": 2.0, "weighting": "none"}))
    assert out["servo_deg"] == pytest.approx(list(want.map([0, 5, 0, 0, 0, 0])))
    assert out["servo_deg"][0] == pytest.approx(190.0)  # servo 1: +1 * 2 deg/N * 5 N
    cfg.write_text(json.dumps({"kappa_fy_deg_per_n": "big"}))
    assert main(["wrench", "preview", "--wrench", "0,5,0,0,0,0", "--config", str(cfg)]) == 2  # bad input
    assert "kappa_fy_deg_per_n" in capsys.readouterr().err
