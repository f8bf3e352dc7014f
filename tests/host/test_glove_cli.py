"""glove monitor and selftest on the glove twin (real firmware on emulated sensors)."""

import io
import json

from glovity.cli.glove import monitor, render_table
from glovity.cli.main import main
from glovity.devices.glove.link import GloveLink, GloveLinkConfig
from glovity.devices.glove.twin import GloveTwin


def test_monitor_json_prints_one_decoded_state_per_line(capsys):
    assert main(["glove", "monitor", "--twin", "--json", "--duration-s", "1.0"]) == 0
    lines = [json.loads(l) for l in capsys.readouterr().out.splitlines() if l.strip()]
    assert len(lines) >= 50  # 100 Hz twin for a second
    seqs = [l["seq"] for l in lines]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    first = lines[-1]
    assert set(first["bend_deg"]) == {"index", "middle", "ring", "little"}
    assert all(first["imu_ok"].values())
    assert 0.0 <= first["thumb_rot_drift_deg"] <= 180.0  # STATE's thumb_rot_drift, decoded


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_monitor_table_shows_state_and_link_stats_and_clears_the_screen_only_on_a_terminal():
    twin = GloveTwin()
    port = twin.start()
    try:
        with GloveLink(GloveLinkConfig(port=port)) as link:
            tty, pipe = _Terminal(), io.StringIO()
            stats = monitor(link, 0.3, False, out=tty)
            monitor(link, 0.3, False, out=pipe)
            table = render_table(link.latest(), stats)
    finally:
        twin.stop()
    assert "\x1b[H\x1b[2J" in tty.getvalue()  # refreshing screen on a terminal
    assert "\x1b" not in pipe.getvalue() and "rate" in pipe.getvalue()  # plain tables into a pipe or a log
    assert "rate" in table and "pinch" in table and "hand:ok" in table and port in table
    assert "drift <=" in table  # the thumb-rotation drift bound from STATE
    assert stats["drops"] == 0 and stats["interrupted"] is False


def test_selftest_exits_non_zero_naming_the_missing_imu(capsys):
    with GloveTwin(motion="rest", missing_imus=("ring",)) as twin:
        rc = main(["glove", "selftest", "--port", twin.path])
        out, err = capsys.readouterr()
        assert rc == 1
        assert "ring:FAIL" in out and "hand:ok" in out
        assert f"glove self-test on {twin.path} FAILED: IMU ring absent" in err
        rc = main(["glove", "selftest", "--port", twin.path, "--json"])
        rep = json.loads(capsys.readouterr().out)
        assert rc == 1 and "IMU ring absent" in rep["failures"] and rep["imu_present"] == 0b101111


def test_selftest_exits_zero_when_every_check_passes(capsys):
    with GloveTwin(motion="rest") as twin:
        assert main(["glove", "selftest", "--port", twin.path]) == 0
    assert "FAILED" not in capsys.readouterr().err
    assert main(["glove", "selftest", "--twin"]) == 0  # --twin holds its hand still for the self-test


def test_calibrate_twin_runs_the_real_command_and_saves_the_span_the_poses_produced(capsys):
    # Regression (issue 9): `glovity glove calibrate --twin` failed 3 of 3 tries: the twin's hand
    # did not follow the poses. The twin's scripted user now holds each pose.
    # (--wait-s 1.0: on a loaded CI host the fused angles need longer to settle after each pose change)
    from glovity.devices.glove.twin import CALIBRATION_POSES as P
    from glovity.paths.retarget import load_calibration

    rc = main(["glove", "calibrate", "--twin", "--no-prompt", "--wait-s", "1.0", "--hold-s", "0.5"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    cal = load_calibration("glovity-glove")
    assert cal is not None and "saved to" in err
    assert json.loads(out.strip().splitlines()[-1])["fist_bend_deg"] == list(cal.fist_bend_deg)
    for o, f, po, pf in zip(cal.open_bend_deg, cal.fist_bend_deg, P["open"]["bends_deg"], P["fist"]["bends_deg"]):
        assert abs(o - po) < 3 and abs(f - pf) < 3, (o, f)
    assert abs(cal.thumb_bend_open_deg - P["open"]["thumb_bend_deg"]) < 3
    assert abs(cal.thumb_bend_closed_deg - P["thumb_flexed"]["thumb_bend_deg"]) < 4
    span = P["thumb_opposed"]["thumb_rot_deg"] - P["open"]["thumb_rot_deg"]
    assert abs((cal.thumb_rot_opposed_deg - cal.thumb_rot_open_deg) - span) < 8
    assert cal.pinch_full == 1.0


def test_config_value_that_is_not_json_is_one_line_exit_2_before_touching_the_glove(capsys):
    rc = main(["glove", "config", "fusion.time_constant_s", "notjson", "--port", "/dev/glovity-no-such-glove"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "value: 'notjson' is not a JSON value" in err and "strings in quotes" in err


def test_config_value_the_glove_refuses_is_exit_2_with_its_reason(capsys):
    rc = main(["glove", "config", "fusion.bias_time_constant_s", "1e-320", "--twin"])
    err = capsys.readouterr().err
    assert rc == 2 and "refused CONFIG_SET fusion.bias_time_constant_s=1e-320: bad argument" in err
    assert "must be 0 (off) or 1..1000 s" in err  # the glove's own reason
    assert main(["glove", "config", "fusion.nope", "1", "--twin"]) == 2
    assert "unknown key fusion.nope" in capsys.readouterr().err


def test_twin_glove_loop_hz_0_is_exit_2_naming_the_option_and_range(capsys):
    rc = main(["twin", "glove", "--loop-hz", "0"])
    err = capsys.readouterr().err
    # the CLI's argument type refuses it before the twin is built (the constructor checks it too, below)
    assert rc == 2 and err.strip().startswith("glovity: error: --loop-hz: 0 is out of range (allowed: 10..200 Hz)")


def test_glove_twin_constructor_refuses_bad_settings_naming_them():
    import pytest

    from glovity.errors import ConfigError

    for kw, text in (
        ({"loop_hz": 0}, "loop_hz: 0 is out of range (allowed: 10..200 Hz)"),
        ({"loop_hz": float("nan")}, "loop_hz: must be a finite number"),
        ({"loop_hz": 250}, "loop_hz: 250 is out of range"),
        ({"motion": "dance"}, "motion: 'dance' is not one of"),
        ({"missing_imus": ("wrist",)}, "missing_imus: 'wrist' is not one of"),
    ):
        with pytest.raises(ConfigError) as e:
            GloveTwin(**kw)
        assert text in str(e.value)
