"""Recorder: round trip, replay-buffer layout, non-blocking appends, quality gates, commit safety, resampling."""

import json
import time

import numpy as np
import pytest
from record_helpers import SMALL_CAM, Producer, check_replay_buffer_contract, in_window, wait_until

from glovity.errors import ConfigError
from glovity.record import Dataset, Recorder, RecorderConfig, RecorderError
from glovity.record import schema as S
from glovity.record.quality import QualityConfig
from glovity.record.resample import NativeStream, build_table, grid, resample_values
from glovity.record.store import DatasetError, _HeldMetadata


def make(tmp_path, **kw):
    return Recorder(RecorderConfig(out_dir=str(tmp_path / "ds"), task="test", **kw))


@pytest.mark.parametrize("images", ["none", "default"])
def test_native_samples_and_timestamps_read_back_exactly_and_the_table_holds_the_last_sample(tmp_path, images):
    with make(tmp_path, table_rate_hz=20.0, image_compressor=images) as rec:
        ft = rec.stream("ft", S.ft(200.0))
        cam = rec.stream("camera_0", SMALL_CAM)
        reports = []
        with Producer(ft, cam) as prod:  # running before the start and after the save: the edges matter
            for _ in range(2):
                rec.start_episode(meta={"height_cm": 3})
                wait_until(time.monotonic() + 0.5)
                calls = []
                reports.append(rec.save_episode(success=True, progress=lambda d, n, c=calls: c.append((d, n))))
                assert calls and calls[0][0] == 0 and calls[0][1] == reports[-1].steps  # a live counter
    ds = Dataset(tmp_path / "ds")
    assert ds.n_episodes == 2
    for i, rep in enumerate(reports):
        rec = ds.episodes[i]
        assert rec["meta"] == {"height_cm": 3} and rec["quality"]["success"] is True
        nat = ds.native(i)
        sent = in_window(prod.ft_sent, rec)
        assert nat["ft"].n == len(sent) > 20  # 200 Hz for 0.5 s, fewer on a loaded machine
        np.testing.assert_array_equal(nat["ft"].t_s, [t for t, _ in sent])
        vals = np.array([v for _, v in sent])
        np.testing.assert_array_equal(nat["ft"].values["wrench_raw"], vals[:, :6])
        np.testing.assert_array_equal(nat["ft"].values["wrench"], vals[:, 6:])
        frames = in_window(prod.cam_sent, rec)
        np.testing.assert_array_equal(nat["camera_0"].t_s, [t for t, _ in frames])
        np.testing.assert_array_equal(nat["camera_0"].values["rgb"][:], np.stack([f for _, f in frames]))
        tab = ds.table(i)
        assert tab["t_s"].dtype == np.float64 and tab["timestamp"].dtype == np.float64
        np.testing.assert_allclose(np.diff(tab["t_s"]), 1 / 20.0, atol=1e-9)
        assert abs(tab["timestamp"][0] - time.time()) < 60  # a Unix time, in float64
        for k, t in enumerate(tab["t_s"]):  # the table value at t is the last sample at or before t
            j = max(jj for jj, (ts, _) in enumerate(sent) if ts <= t)
            np.testing.assert_array_equal(tab["ft_wrench"][k], np.float32(sent[j][1][6:]))
            jf = max(jj for jj, (ts, _) in enumerate(frames) if ts <= t)
            np.testing.assert_array_equal(tab["camera_0"][k], frames[jf][1])
        assert rep.steps == tab["t_s"].shape[0] and rep.index == i
    check_replay_buffer_contract(ds.path)
    cam = ds.root["data"]["camera_0"]
    assert (cam.compressor is None) == (images == "none")


def test_store_opens_with_zarr_2_and_matches_the_replay_buffer_layout(tmp_path):
    with make(tmp_path, table_rate_hz=30.0) as rec:
        for name, sch in [("glove", S.glove()), ("arm", S.arm()), ("arm_cmd", S.arm_cmd()), ("hand", S.hand())]:
            rec.stream(name, sch)
        hc = rec.stream("hand_cmd", S.hand_cmd())
        cam = rec.stream("camera_0", SMALL_CAM)
        steps = []
        for _ in range(2):
            rec.start_episode()
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                t = time.monotonic()
                for name in ("glove", "arm", "arm_cmd", "hand"):
                    rec.streams[name].append(t, np.zeros(rec.streams[name].schema.width))
                hc.append(t, (1, 2, 3, 4, 5, 6))
                cam.append(t, np.full((24, 32, 3), 7, np.uint8))
                time.sleep(0.01)
            steps.append(rec.save_episode().steps)
    path = tmp_path / "ds" / "replay.zarr"
    check_replay_buffer_contract(path)
    import zarr

    root = zarr.open(str(path), mode="r")
    np.testing.assert_array_equal(root["meta"]["episode_ends"][:], np.cumsum(steps))
    expected = {"t_s", "timestamp", "camera_0", "agent_pose", "action", "hand_cmd_angles"}
    expected |= {f"glove_{f.name}" for f in S.glove().fields if f.table}
    expected |= {"arm_q_rad", "arm_tcp_pose", "arm_cmd_tcp_target", "arm_cmd_q_target", "hand_angles", "hand_forces_g"}
    assert set(root["data"].keys()) == expected
    assert root["data"]["agent_pose"].shape[1:] == (12,) and root["data"]["action"].shape[1:] == (12,)
    assert root["data"]["camera_0"].shape[1:] == (24, 32, 3) and root["data"]["camera_0"].dtype == np.uint8
    assert root["data"]["glove_pinch"].shape[1:] == (1,)
    assert root["data"]["action"][0, 6:].tolist() == [1, 2, 3, 4, 5, 6]  # arm target, then hand command
    assert "glove" in root["native"]["episode_000001"]


def test_a_full_queue_drops_and_counts_and_append_never_blocks(tmp_path):
    with make(tmp_path, queue_samples=16, writer_period_s=0.2) as rec:
        st = rec.stream("ft", S.ft(100.0))
        rec.start_episode()
        refused, worst = 0, 0.0
        for k in range(20000):
            t0 = time.perf_counter()
            ok = st.append(time.monotonic(), (float(k),) * 12)
            worst = max(worst, time.perf_counter() - t0)
            refused += not ok
        rep = rec.save_episode()
    assert refused > 1000  # the writer wakes every 0.2 s: most of them found the queue full
    assert rep.quality["streams"]["ft"]["dropped"] == refused
    assert "dropped" in rep.flag_codes()
    assert worst < 0.05  # no append waited for the writer (a GIL switch is the worst case)


def _c_calls(fn) -> int:
    """How many C functions (numpy, builtins, file writes) fn calls on this thread."""
    import sys

    n = [0]

    def prof(frame, event, arg):
        if event == "c_call":
            n[0] += 1

    sys.setprofile(prof)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return n[0]


def test_the_writer_stores_a_batch_with_a_fixed_number_of_calls_whatever_its_length(tmp_path):
    """Regression (issue 13: recording added 0.88 ms to the twin wrench path's p99): the recorder's thread
    converted and checked every queued sample on its own (~10 numpy calls each), holding the GIL the control
    threads need for 0.1-1 ms per wake, 50 wakes a second. A batch is converted in one go now."""
    with make(tmp_path, end_grace_s=0.0) as rec:
        ft = rec.stream("ft", S.ft(100.0))
        rec.start_episode()
        ep, t0 = rec._ep, time.monotonic()

        def batch(n, k0):
            return [(t0 + (k0 + k) * 1e-6, (float(k0 + k),) * 12) for k in range(n)]  # all before the save

        b10, b1000 = batch(10, 0), batch(1000, 10)
        small = _c_calls(lambda: rec._write_rows(ep, ft, b10, ep.t_start_s - 1.0, np.inf))
        large = _c_calls(lambda: rec._write_rows(ep, ft, b1000, ep.t_start_s - 1.0, np.inf))
        assert large == small < 60, (small, large)  # per batch, not per sample (it was ~10 per sample)
        wait_until(t0 + 0.002)
        rep = rec.save_episode()
    nat = Dataset(tmp_path / "ds").native(0)["ft"]
    assert rep.quality["streams"]["ft"]["samples"] == nat.n == 1010
    np.testing.assert_array_equal(nat.t_s, [t for t, _ in b10 + b1000])
    np.testing.assert_array_equal(nat.values["wrench"][:, 0], np.arange(1010.0))


def test_a_batch_with_one_odd_sample_stores_the_others_and_counts_the_bad_ones(tmp_path):
    """The batch's fallback: one entry per field is flattened, a wrong width or a non-finite time is counted bad."""
    with make(tmp_path, end_grace_s=0.0) as rec:
        ft = rec.stream("ft", S.ft(100.0))
        rec.start_episode()
        t = rec._ep.t_start_s  # the samples are stamped before the save
        good = [(t + 1e-6, (1.0,) * 12), (t + 2e-6, ((2.0,) * 6, np.full(6, 3.0)))]
        for batch in ([(t + 3e-6, (4.0,) * 12), (t + 4e-6, (5.0,) * 11)], [(float("inf"), (6.0,) * 12)]):
            rec._write_rows(rec._ep, ft, batch, rec._ep.t_start_s - 1.0, np.inf)
        rec._write_rows(rec._ep, ft, good, rec._ep.t_start_s - 1.0, np.inf)
        rep = rec.save_episode()
    nat = Dataset(tmp_path / "ds").native(0)["ft"]
    assert rep.quality["streams"]["ft"]["bad"] == 2 and "bad_samples" in rep.flag_codes()
    np.testing.assert_array_equal(nat.values["wrench_raw"][:, 0], [1.0, 2.0, 4.0])
    np.testing.assert_array_equal(nat.values["wrench"][:, 0], [1.0, 3.0, 4.0])


def test_appends_outside_an_episode_are_refused_and_cost_nothing(tmp_path):
    with make(tmp_path) as rec:
        st = rec.stream("ft", S.ft())
        assert st.append(time.monotonic(), (0.0,) * 12) is False
        assert st.dropped == 0


def test_injected_stalls_saturation_missed_frames_and_no_contact_show_up_in_the_flags(tmp_path):
    with make(tmp_path, table_rate_hz=10.0, end_grace_s=0.0) as rec:
        ft = rec.stream("ft", S.ft(100.0))
        fc = rec.stream("forearm_cmd", S.forearm_cmd(100.0, min_deg=[150] * 4, max_deg=[210] * 4))
        cam = rec.stream("camera_0", SMALL_CAM)
        slow = rec.stream("erm_cmd", S.erm_cmd(60.0))
        rec.start_episode()
        t0 = time.monotonic()
        wait_until(t0 + 1.2)
        n = int((time.monotonic() - t0) * 100)  # samples up to now: the streams end with the episode
        for k in range(n):
            t = t0 + k * 0.01
            fc.append(t, (180.0, 210.0 if k == 20 else 180.0, 180.0, 180.0))  # servo 2 at its limit once
            if 0.4 <= k * 0.01 < 0.8:
                continue  # FT stall: 0.4 s without a sample
            fz = 320.0 if k == 10 else 1.0  # one sample beyond the FT300's 300 N range
            ft.append(t, (0, 0, fz, 0, 0, 0, 0, 0, 0.5, 0, 0, 0))  # compensated force 0.5 N: never a contact
        for k in range(36):
            if k % 3 == 1:
                continue  # the camera misses every third frame
            cam.append(t0 + k / 30.0, np.full((24, 32, 3), k, np.uint8))
        for k in range(12):
            slow.append(t0 + k * 0.1, (0.0,) * 5)  # 10 Hz on a 60 Hz stream
        rep = rec.save_episode(success=False)
    flags = {(f["code"], f["stream"]) for f in rep.flags}
    assert ("stale", "ft") in flags
    assert ("saturated", "ft") in flags and ("saturated", "forearm_cmd") in flags
    assert rep.quality["streams"]["ft"]["saturated"] == {"wrench_raw": 1}
    assert rep.quality["streams"]["forearm_cmd"]["saturated"] == {"goal_deg": 1}
    assert ("late", "camera_0") in flags and rep.quality["streams"]["camera_0"]["missed"] == 12
    assert ("cadence", "erm_cmd") in flags
    assert ("no_contact", "ft") in flags and rep.quality["contact"]["exceeded"] is False
    assert ("unsuccessful", None) in flags and not rep.ok
    assert not {f for f in flags if f[1] == "forearm_cmd"} - {("saturated", "forearm_cmd")}
    stored = Dataset(tmp_path / "ds").episodes[0]["quality"]  # the same gates, in the episode's metadata
    assert {(f["code"], f["stream"]) for f in stored["flags"]} == flags


def test_a_clean_episode_with_contact_has_no_flags(tmp_path):
    with make(tmp_path, table_rate_hz=10.0) as rec:
        ft = rec.stream("ft", S.ft(100.0))
        rec.start_episode()
        t0 = time.monotonic()
        wait_until(t0 + 0.6)
        for k in range(int((time.monotonic() - t0) * 100)):
            ft.append(t0 + k * 0.01, (0, 0, 5.0, 0, 0, 0, 0, 0, 5.0, 0, 0, 0))
        rep = rec.save_episode(success=True)
    assert rep.flags == [] and rep.ok and rep.quality["contact"]["max_force_n"] == 5.0


def test_the_arm_targets_silence_while_the_clutch_is_released_is_not_flagged_a_tracker_silence_is(tmp_path):
    # regression: every twin episode was flagged "stale arm_cmd": the arm path sends targets only while
    # the operator holds the clutch, so its silences are the operator's, not a stream's fault
    with make(tmp_path, table_rate_hz=10.0, end_grace_s=0.0) as rec:
        ft = rec.stream("ft", S.ft(100.0))
        cmd = rec.stream("arm_cmd", S.arm_cmd(100.0))
        pose = rec.stream("tracker", S.tracker(100.0))
        rec.start_episode()
        t0 = time.monotonic()
        wait_until(t0 + 1.2)
        for k in range(int((time.monotonic() - t0) * 100)):
            t = t0 + k * 0.01
            ft.append(t, (0, 0, 5.0, 0, 0, 0, 0, 0, 5.0, 0, 0, 0))
            if 0.3 <= k * 0.01 < 0.8:
                continue  # clutch released for 0.5 s (and, for the test, the tracker silent as long)
            cmd.append(t, (0.0,) * 12)
            pose.append(t, (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
        rep = rec.save_episode(success=True)
    flags = {(f["code"], f["stream"]) for f in rep.flags}
    assert ("stale", "tracker") in flags
    assert not {f for f in flags if f[1] == "arm_cmd"}
    assert rep.quality["streams"]["arm_cmd"]["max_gap_s"] > 0.4  # the silence is measured, only not gated


def test_discard_keeps_nothing_and_the_next_saved_episode_takes_the_next_index(tmp_path):
    with make(tmp_path) as rec:
        ft = rec.stream("ft", S.ft())
        for action in ("save", "discard", "save"):
            rec.start_episode()
            ft.append(time.monotonic(), (1.0,) * 12)
            if action == "save":
                rec.save_episode()
            else:
                rec.discard_episode()
        assert rec.episodes_saved == 2
    ds = Dataset(tmp_path / "ds")
    assert ds.n_episodes == 2 and not list((tmp_path / "ds" / ".staging").iterdir())


def test_lifecycle_calls_in_the_wrong_state_are_clear_errors(tmp_path):
    rec = make(tmp_path)
    with pytest.raises(RecorderError, match="not open"):
        rec.start_episode()
    with rec:
        with pytest.raises(RecorderError, match="no streams"):
            rec.start_episode()
        rec.stream("ft", S.ft())
        with pytest.raises(RecorderError, match="no episode"):
            rec.save_episode()
        rec.start_episode()
        with pytest.raises(RecorderError, match="already being recorded"):
            rec.start_episode()
        with pytest.raises(RecorderError, match="before starting"):
            rec.stream("glove", S.glove())
    with pytest.raises(ConfigError, match="table_rate_hz"):
        RecorderConfig(out_dir="x", table_rate_hz=0).validate()


def test_a_second_recorder_on_the_same_directory_is_refused(tmp_path):
    with make(tmp_path):
        with pytest.raises(DatasetError, match="another process"):
            make(tmp_path).open()


def test_an_episode_with_other_table_columns_is_refused_before_it_starts(tmp_path):
    with make(tmp_path) as rec:
        ft = rec.stream("ft", S.ft())
        rec.start_episode()
        ft.append(time.monotonic(), (1.0,) * 12)
        rec.save_episode()
    with make(tmp_path) as rec:
        rec.stream("glove", S.glove())
        with pytest.raises(DatasetError, match="other table columns"):
            rec.start_episode()


def test_a_crash_inside_the_commit_leaves_every_earlier_episode_intact_and_the_next_open_repairs(tmp_path, monkeypatch):
    with make(tmp_path) as rec:
        ft = rec.stream("ft", S.ft())
        cam = rec.stream("camera_0", SMALL_CAM)
        rec.start_episode()
        ft.append(time.monotonic(), (1.0,) * 12)
        cam.append(time.monotonic(), np.full((24, 32, 3), 1, np.uint8))
        rec.save_episode()
        first_table = Dataset(tmp_path / "ds").table(0)
        publish = _HeldMetadata.publish

        def crash_at_the_commit_point(self, key):
            if key == "meta/episode_ends/.zarray":
                raise OSError("simulated crash just before the commit point")
            publish(self, key)

        monkeypatch.setattr(_HeldMetadata, "publish", crash_at_the_commit_point)
        rec.start_episode()
        wait_until(time.monotonic() + 0.3)
        ft.append(time.monotonic(), (2.0,) * 12)
        cam.append(time.monotonic(), np.full((24, 32, 3), 2, np.uint8))
        with pytest.raises(RecorderError, match="simulated crash"):
            rec.save_episode()
        monkeypatch.setattr(_HeldMetadata, "publish", publish)
        # every data array already holds the new rows; episode_ends does not list them
        ds = Dataset(tmp_path / "ds")
        assert ds.n_episodes == 1 and ds.uncommitted()["table_rows_beyond_episode_ends"]
        for key, v in first_table.items():  # episode 0 reads exactly as before
            np.testing.assert_array_equal(ds.table(0)[key], v)
        assert ds.uncommitted()["orphan_native"] == ["episode_000001"]
    with make(tmp_path, recover_partial=True) as rec:  # the next open trims and recovers the orphan
        assert len(rec.recovered) == 1 and "recovered" in rec.recovered[0].flag_codes()
    ds = Dataset(tmp_path / "ds")
    check_replay_buffer_contract(ds.path)
    assert ds.n_episodes == 2 and ds.episodes[1]["recovered"] is True
    for key, v in first_table.items():
        np.testing.assert_array_equal(ds.table(0)[key], v)
    assert ds.table(1)["ft_wrench"][-1, 0] == 2.0 and ds.table(1)["camera_0"][-1, 0, 0, 0] == 2


def test_grid_and_resampling_hold_and_linear():
    g = grid(1.0, 2.0, 4.0)
    np.testing.assert_allclose(g, [1.0, 1.25, 1.5, 1.75, 2.0])
    t = np.array([1.0, 1.3, 1.9])
    v = np.array([[0.0], [3.0], [9.0]])
    np.testing.assert_array_equal(resample_values(t, v, g, "hold")[:, 0], [0, 0, 3, 3, 9])
    np.testing.assert_allclose(resample_values(t, v, g, "linear")[:, 0], [0, 2.5, 5, 7.5, 9])
    assert np.isnan(resample_values(np.zeros(0), np.zeros((0, 2)), g, "hold")).all()


def test_the_table_starts_when_every_stream_has_data_and_aliases_concatenate():
    arm = NativeStream(S.arm(), np.array([0.0, 1.0]), {"q_rad": np.zeros((2, 6)), "tcp_pose": np.ones((2, 6))})
    hand = NativeStream(S.hand(), np.array([0.5, 1.0]), {"angles": np.full((2, 6), 2.0), "forces_g": np.zeros((2, 6))})
    t, cols, _ = build_table(
        {"arm": arm, "hand": hand}, 0.0, 1.0, 10.0, {"agent_pose": ("arm.tcp_pose", "hand.angles")}
    )
    assert t[0] == 0.5 and t.shape == (6,)
    np.testing.assert_array_equal(cols["agent_pose"][0], [1] * 6 + [2] * 6)


def test_quality_config_names_the_bad_field():
    with pytest.raises(ConfigError, match="late_tolerance"):
        QualityConfig(late_tolerance=2).validate()


def test_episode_record_is_json_in_the_store(tmp_path):
    with make(tmp_path) as rec:
        rec.stream("ft", S.ft()).append(0.0, (0,) * 12)
        rec.start_episode(task="page_flip")
        rec.save_episode()
    attrs = json.loads((tmp_path / "ds" / "replay.zarr" / "meta" / ".zattrs").read_text())
    (ep,) = attrs["episodes"]
    assert ep["task"] == "page_flip" and ep["wall_anchor"]["uncertainty_s"] < 0.01


class _FakeHandPath:
    """What tap_hand_path reads of the runtime's HandPath: its bus's config, its own, and the observers."""

    def __init__(self, bus_cfg, path_cfg):
        self.bus = type("Bus", (), {"config": bus_cfg, "listeners": []})()
        self.bus.add_listener = self.bus.listeners.append
        self.bus.remove_listener = self.bus.listeners.remove
        self.config = path_cfg
        self.on_command = self.on_haptics = None


def test_the_hand_force_streams_are_gated_at_the_rate_the_bus_guarantees_and_the_haptics_stale_time(tmp_path):
    # regression: the hand and erm_cmd streams' nominal rate assumed a read after every glove-frame write
    # (50 Hz); the bus defers a read that would meet the next frame, so loaded twins read forces at 36-45 Hz
    # and every episode was flagged for cadence, and a 0.12 s silence the haptics path tolerates (its
    # hand_stale_s is 0.2 s) was flagged stale
    from glovity.devices.rh56.bus import HandBusConfig
    from glovity.paths.hand_path import HandPathConfig
    from glovity.record.taps import tap_hand_path

    with make(tmp_path, table_rate_hz=10.0, end_grace_s=0.0) as rec:
        tap = tap_hand_path(rec, _FakeHandPath(HandBusConfig(max_read_gap_s=0.02), HandPathConfig(hand_stale_s=0.2)))
        hand, erm = tap.streams["hand"], tap.streams["erm_cmd"]
        assert hand.schema.rate_hz == erm.schema.rate_hz == pytest.approx(25.0)  # 3 of 6 reads, one per 20 ms
        assert hand.schema.stale_s == erm.schema.stale_s == 0.2
        rec.start_episode()
        t0 = time.monotonic()
        wait_until(t0 + 1.5)
        t, k = t0, 0
        while t < t0 + 1.4:  # 40 Hz with one 0.12 s silence
            hand.append(t, (500.0,) * 12)
            erm.append(t, (0.0,) * 5)
            k += 1
            t = t0 + k * 0.025 + (0.095 if k > 20 else 0.0)
        rep = rec.save_episode(success=True)
    assert not {f["stream"] for f in rep.flags} & {"hand", "erm_cmd"}, rep.flags
