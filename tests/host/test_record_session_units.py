"""The pieces of `glovity record` and `glovity dataset replay` that need no twin: the arm replay's limits,
the live counter, the [record] config and the refusals that come before any device is opened."""

import io
import subprocess
import sys
import time

import numpy as np
import pytest

from glovity.devices.arm import kinematics as kin
from glovity.errors import ConfigError
from glovity.paths.arm import ArmPathConfig
from glovity.record.progress import Progress
from glovity.record.replay import ArmReplay
from glovity.runtime.rig_config import rig_config_from_mapping

Q0 = np.array([0.0, -1.4, 1.6, -1.8, -1.57, 0.0])  # a pose well inside the default box


def test_arm_replay_moves_toward_a_far_target_no_faster_than_the_arm_paths_limits_and_stays_in_the_box():
    cfg = ArmPathConfig()
    lim = cfg.limits
    ar = ArmReplay(cfg, Q0)
    start = kin.fk_pose(Q0, cfg.tcp_offset)
    far = np.array(start, float)
    far[:3] += [0.3, 0.0, 5.0]  # 5 m up: far outside the box
    prev_p, prev_q = np.array(start[:3]), Q0.copy()
    for k in range(200):
        q = ar.step(0.01 * (k + 1), far)
        assert q is not None
        p = np.asarray(kin.fk_pose(q, cfg.tcp_offset)[:3])
        assert np.linalg.norm(p - prev_p) <= min(lim.tcp_step_max_m, lim.tcp_speed_max_m_s * 0.01) + 1e-6
        assert np.max(np.abs(q - prev_q)) / 0.01 <= lim.joint_speed_max_rad_s * (1 + 1e-9)
        assert np.all(p <= np.asarray(lim.box_upper_m) + 1e-9)
        prev_p, prev_q = p, q
    assert prev_p[2] == pytest.approx(lim.box_upper_m[2], abs=1e-3)  # it went up and stopped at the box
    assert ar.limited == 200


def test_arm_replay_follows_a_reachable_target_exactly_once_there():
    cfg = ArmPathConfig()
    ar = ArmReplay(cfg, Q0)
    target = np.array(kin.fk_pose(Q0, cfg.tcp_offset), float)
    target[0] += 0.01
    for k in range(50):
        q = ar.step(0.01 * (k + 1), target)
    np.testing.assert_allclose(kin.fk_pose(q, cfg.tcp_offset)[:3], target[:3], atol=1e-6)


def test_progress_prints_a_line_at_most_every_period_in_a_log_and_one_at_the_end():
    out = io.StringIO()
    bar = Progress("replay", total=100, unit="commands", out=out, every_s=3600.0)
    for i in range(100):
        bar.update(i + 1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("replay: 1/100 commands") and lines[-1].startswith("replay: 100/100 commands (100 %)")
    assert len(lines) == 2


BASE = {"glove": {"port": "/dev/null"}, "hand": {"port": "/dev/null"}}


def test_the_record_section_sets_the_table_rate_and_names_a_bad_field():
    cfg = rig_config_from_mapping({**BASE, "record": {"table_steps": 200, "table_s": 17.0}})
    assert cfg.record.table_rate_hz == pytest.approx(200 / 17)
    assert rig_config_from_mapping(BASE).record.table_rate_hz == pytest.approx(150 / 13)
    with pytest.raises(ConfigError, match=r"record\.table_steps: 0 is out of range"):
        rig_config_from_mapping({**BASE, "record": {"table_steps": 0}})
    with pytest.raises(ConfigError, match=r"unknown config field record\.rate"):
        rig_config_from_mapping({**BASE, "record": {"rate": 3}})


def _glovity(*args, stdin=subprocess.DEVNULL):
    return subprocess.run(
        [sys.executable, "-m", "glovity", *args], capture_output=True, text=True, stdin=stdin, timeout=60
    )


def test_record_refuses_without_keys_or_episodes_and_an_episode_length_without_episodes(tmp_path):
    r = _glovity("record", "--out", str(tmp_path / "ds"))
    assert r.returncode == 2 and "stdin is not a terminal" in r.stderr and "--episodes N" in r.stderr
    r = _glovity("record", "--out", str(tmp_path / "ds"), "--episode-s", "3")
    assert r.returncode == 2 and "--episode-s: give it with --episodes N" in r.stderr
    assert not (tmp_path / "ds").exists()  # refused before the dataset or any device was touched


def test_replay_to_a_real_rig_config_needs_the_confirmation_before_any_device_is_opened(tmp_path):
    from glovity.record import Recorder, RecorderConfig
    from glovity.record import schema as S
    from glovity.runtime.rig_config import shipped_configs

    with Recorder(RecorderConfig(out_dir=str(tmp_path / "ds"))) as rec:
        st = rec.stream("hand_cmd", S.hand_cmd(100.0))
        rec.start_episode()
        t = time.monotonic()
        for k in range(20):
            st.append(t + 0.01 * k, (500.0,) * 6)
        rec.save_episode()
    real = next(p for p in shipped_configs() if p.name == "ur5e-rh56-ft300.toml")
    r = _glovity("dataset", "replay", str(tmp_path / "ds"), "0", "--config", str(real))
    assert r.returncode == 2 and "--confirm-real-rig" in r.stderr and "REAL rig" in r.stderr, r.stderr
    r = _glovity("dataset", "replay", str(tmp_path / "ds"), "5")
    assert r.returncode == 2 and "EPISODE: 5 is not an episode" in r.stderr, r.stderr


class _SettlingRuntime:
    """A runtime whose hand path is safe (its start-up) until `ok_at_s`, then every path and device is OK."""

    def __init__(self, ok_at_s: float | None):
        self.t_start_s = time.monotonic()
        self.ok_at_s = ok_at_s
        self.polls = 0

    def status(self) -> dict:
        self.polls += 1
        ok = self.ok_at_s is not None and time.monotonic() - self.t_start_s >= self.ok_at_s
        return {
            "paths": {"hand": {"safe": not ok}, "wrench": {"safe": False}},
            "devices": {"hand": {"state": "ok" if ok else "stale"}, "ft300": {"state": "ok"}},
        }


def _settling_session(tmp_path, rt):
    from glovity.record.session import RecordOptions, RecordSession

    s = RecordSession(RecordOptions(out_dir=str(tmp_path / "ds")))
    s.runtime = rt
    s.SETTLE_S, s.SETTLE_AFTER_START_S, s.SETTLE_TIMEOUT_S = 0.2, 0.4, 3.0
    return s


def test_the_first_episode_waits_until_every_path_and_device_has_been_ok_for_the_settle_time(tmp_path):
    # regression: episode 0 of every twin recording was flagged "stale hand" by the RH56's start-up
    rt = _SettlingRuntime(ok_at_s=0.5)
    s = _settling_session(tmp_path, rt)
    assert s._settle() is True
    waited = time.monotonic() - rt.t_start_s
    assert waited >= 0.5 + 0.2  # OK from 0.5 s, then OK for SETTLE_S
    assert waited < 3.0 and rt.polls > 2


def test_a_rig_that_never_settles_is_recorded_anyway_after_the_timeout_and_says_so(tmp_path):
    rt = _SettlingRuntime(ok_at_s=None)
    s = _settling_session(tmp_path, rt)
    s.SETTLE_TIMEOUT_S = 0.5
    t0 = time.monotonic()
    assert s._settle() is False
    assert time.monotonic() - t0 >= 0.5
