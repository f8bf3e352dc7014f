"""The glove twin (real firmware main loop on emulated sensors) through its pty and GloveLink."""

from __future__ import annotations

import time

import pytest

from glovity.devices.glove.link import CommandError, GloveLink, GloveLinkConfig
from glovity.devices.glove.twin import GloveTwin


def _until(cond, timeout_s=4.0) -> bool:
    """Wait until cond() holds (a deadline, not a fixed sleep: the twin's loop runs late on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _settle(link, cond, timeout_s=4.0):
    """Wait until cond(latest state) holds; returns the state (or the last one seen)."""
    deadline = time.monotonic() + timeout_s
    s = None
    while time.monotonic() < deadline:
        s = link.latest()
        if s is not None and cond(s):
            return s
        time.sleep(0.02)
    return s


@pytest.fixture
def twin_link():
    with GloveTwin(motion="rest", loop_hz=100) as twin:
        with GloveLink(GloveLinkConfig(port=twin.path)) as link:
            yield twin, link


def test_stream_decodes_and_bends_track_the_hand_pose(twin_link):
    twin, link = twin_link
    assert link.info.glove_id == "glovity-glove"
    for pose in ([20.0, 40.0, 60.0, 80.0], [75.0, 50.0, 25.0, 5.0]):
        twin.set_pose(bends_deg=pose, thumb_bend_deg=30.0)
        s = _settle(link, lambda s, pose=pose: all(abs(b - p) < 3.0 for b, p in zip(s.bend_deg, pose)))
        assert s is not None
        assert all(abs(b - p) < 3.0 for b, p in zip(s.bend_deg, pose)), (s.bend_deg, pose)
        assert abs(s.thumb_bend_deg - 30.0) < 4.0
        assert s.imu_ok == (True,) * 6
    st = link.stats
    assert st["drops"] == 0 and st["crc_errors"] == 0 and st["states"] > 50


def test_thumb_rotation_on_the_twin_follows_5_to_60_deg_instead_of_minus_1_5_and_does_not_drift(twin_link):
    # the bug: without a ZERO the rotation read -1.5 -> -3 deg for 5 -> 60 deg and drifted -1.5 deg/s
    twin, link = twin_link
    time.sleep(1.5)  # the glove at rest after boot: the rest calibration measures the gyro biases
    twin.set_pose(thumb_rot_deg=5.0, thumb_bend_deg=10.0)
    s = _settle(link, lambda s: abs(s.thumb_rot_deg - 5.0) < 2.0)
    assert abs(s.thumb_rot_deg - 5.0) < 2.0, (s.thumb_rot_deg, twin.true_pose())
    twin.set_pose(thumb_rot_deg=60.0, thumb_bend_deg=10.0, ramp_s=1.0)
    assert _until(lambda: twin.true_pose()["thumb_rot_deg"] == 60.0), twin.true_pose()  # the 1 s ramp is over
    s = _settle(link, lambda s: abs(s.thumb_rot_deg - 60.0) < 3.0)
    assert abs(s.thumb_rot_deg - 60.0) < 3.0, s.thumb_rot_deg
    r0 = link.latest().thumb_rot_deg
    time.sleep(3.0)
    r1 = link.latest().thumb_rot_deg
    assert abs(r1 - r0) < 0.5, (r0, r1)  # the old drift was 4.5 deg in 3 s
    assert abs(link.latest().thumb_bend_deg - 10.0) < 3.0


def test_pinch_level_follows_the_scripted_pinch(twin_link):
    twin, link = twin_link
    twin.hold_pinch(0.0)
    s = _settle(link, lambda s: s.pinch == 0.0)
    assert s.pinch == 0.0
    twin.hold_pinch(1.0)
    s = _settle(link, lambda s: s.pinch == 1.0)
    assert s.pinch == 1.0 and s.hall_uv > 1_900_000


def test_haptics_reach_the_pwms_and_the_watchdog_stops_them(twin_link):
    twin, link = twin_link
    end = time.monotonic() + 0.6
    while time.monotonic() < end:  # a host streaming haptics at 50 Hz keeps them on
        link.send_haptics([1.0, 0.5, 0.0, 0.25, 0.75])
        time.sleep(0.02)
    link.send_haptics([1.0, 0.5, 0.0, 0.25, 0.75])
    t_last = time.monotonic()

    def applied() -> bool:
        duty = twin.erm_duty()
        return duty[0] == 1.0 and abs(duty[1] - 0.5) < 0.01 and duty[2] == 0.0 and abs(duty[4] - 0.75) < 0.01

    assert _until(applied, 2.0), twin.erm_duty()
    s = _settle(link, lambda s: abs(s.erm_duty[3] - 0.25) < 0.01)  # the glove reports what it applies
    assert not s.flags & 1 and abs(s.erm_duty[3] - 0.25) < 0.01
    # no command any more: the watchdog (200 ms) stops them, not sooner
    assert _until(lambda: twin.erm_duty() == [0.0] * 5, 3.0), twin.erm_duty()
    assert time.monotonic() - t_last >= 0.2
    s = _settle(link, lambda s: s.flags & 1)
    assert s.flags & 1 and s.erm_duty == (0.0,) * 5


def test_config_commands_validate_and_apply(twin_link):
    twin, link = twin_link
    assert link.config_get("erm.watchdog_ms") == 200
    assert link.config_set("fusion.time_constant_s", 0.4) == 0.4
    assert abs(twin.rig.app.fusion.beta_pt.value(10000) - 0.025 * 32768) <= 2  # dt / tau
    with pytest.raises(CommandError, match="bad argument"):
        link.config_set("fusion.time_constant_s", 0.001)
    with pytest.raises(CommandError, match="unknown key"):
        link.config_get("fusion.no_such_key")
    assert link.config_get("fusion.time_constant_s") == 0.4
    link.config_save()
    link.config_set("loop_hz", 200)
    s0 = link.latest()
    time.sleep(1.0)
    s1 = link.latest()
    hz = (s1.seq - s0.seq) / (s1.t_device_s - s0.t_device_s)
    assert 130 < hz < 230  # 200 Hz configured (100 Hz before)


def test_missing_imu_clears_its_health_bit_and_stream_continues(twin_link):
    twin, link = twin_link
    twin.set_imu_fault("ring", "timeout")
    s = _settle(link, lambda s: not s.imu_ok[4])
    assert s.imu_ok == (True, True, True, True, False, True)
    n = link.stats["states"]
    assert _until(lambda: link.stats["states"] > n + 15), (n, link.stats["states"])  # the stream goes on
    twin.set_imu_fault("ring", None)
    s = _settle(link, lambda s: all(s.imu_ok))
    assert all(s.imu_ok)


def test_selftest_zero_and_hall_calibration(twin_link):
    twin, link = twin_link
    rep = link.selftest()
    assert rep["imu_present"] == 63 and rep["imu_sane"] == 63 and rep["hall_ok"] and rep["erm_ok"] == 31
    twin.set_pose(bends_deg=[0.0] * 4)
    link.zero()
    twin.hold_pinch(0.0)
    _settle(link, lambda s: s.pinch == 0.0)  # the scripted hand moves there in 0.3 s (later on a loaded machine)
    open_uv = link.calibrate_hall(1)
    twin.hold_pinch(1.0)
    _settle(link, lambda s: s.pinch == 1.0)
    pinched_uv = link.calibrate_hall(2)
    assert link.calibrate_hall(3) == link.config_get("hall.h_high_uv")
    assert open_uv < link.config_get("hall.h_low_uv") < link.config_get("hall.h_high_uv") < pinched_uv


def test_repl_command_ends_the_firmware_loop_with_motors_off(twin_link):
    twin, link = twin_link
    link.send_haptics([1.0] * 5)
    time.sleep(0.05)
    link.repl()
    deadline = time.monotonic() + 2
    while twin.running and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not twin.running
    assert twin.erm_duty() == [0.0] * 5
    assert twin.error is None


def test_cli_twin_glove_prints_its_port_and_serves_until_sigterm():
    import json
    import signal
    import subprocess
    import sys

    p = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", "glove", "--motion", "pinch", "--loop-hz", "200"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        info = json.loads(p.stdout.readline())
        assert info["device"] == "glove" and info["loop_hz"] == 200 and info["motion"] == "pinch"
        with GloveLink(GloveLinkConfig(port=info["port"])) as link:
            assert link.wait_state(2.0) is not None
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 130  # stopped by a signal, like every glovity command


def test_cli_calibrate_hall_on_the_twin_and_readdress_dry_run(capsys):
    import json

    from glovity.cli.main import main

    assert main(["glove", "calibrate-hall", "--twin", "--yes"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out.strip().splitlines()[-1])
    assert res["open_uv"] < res["h_low_uv"] < res["h_high_uv"] < res["pinched_uv"]
    assert (
        main(["glove", "readdress-imu", "--from", "0x50", "--to", "0x54", "--dry-run", "--port", "/dev/ttyACM7"]) == 0
    )
    cmd = capsys.readouterr().out
    assert "connect /dev/ttyACM7 exec" in cmd and "r.run(0x50, 0x54, 0)" in cmd
    assert main(["glove", "readdress-imu", "--to", "0x90", "--dry-run"]) == 2


def test_replayed_trace_drives_the_twin(tmp_path):
    from glovity.devices.glove.twin import load_trace

    path = tmp_path / "trace.csv"
    path.write_text(
        "t_s,index,middle,ring,little,thumb_bend,thumb_rot,pinch_mm\n0,50,50,50,50,20,10,30\n10,50,50,50,50,20,10,30\n"
    )
    with GloveTwin(motion=load_trace(str(path))) as twin:
        with GloveLink(GloveLinkConfig(port=twin.path)) as link:
            s = _settle(link, lambda s: all(abs(b - 50.0) < 3.0 for b in s.bend_deg))
            assert all(abs(b - 50.0) < 3.0 for b in s.bend_deg), s.bend_deg
    bad = tmp_path / "bad.csv"
    bad.write_text("0,1,2\n")
    with pytest.raises(ValueError, match="8 or 11 columns"):
        load_trace(str(bad))
