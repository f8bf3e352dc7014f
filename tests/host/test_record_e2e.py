"""End to end on the twins: the teleop runtime on each device's twin (glove twin -> GloveLink -> RH56 twin
with haptics back, FT300 twin -> wrench path -> forearm twin) recorded through the Recorder API and the
taps, read back with the same values and timestamps as the devices and paths delivered them."""

import threading
import time

import numpy as np
import pytest
from record_helpers import check_replay_buffer_contract, wait_for, wait_until

from glovity.record import Dataset, Recorder, RecorderConfig
from glovity.record.session import RecordSession
from glovity.record.taps import ft_values, glove_values, hand_values, tap_rig
from glovity.runtime.rig_config import rig_config_from_mapping
from glovity.runtime.runtime import Runtime

TWINS = {
    "twin": {"kind": "devices", "operator": "none", "glove_motion": "demo", "hand_object": "card"},
    "glove": {"port": "twin"},
    "hand": {"port": "twin"},
    "ft300": {"port": "twin", "tare": "none"},
    "forearm": {"port": "twin", "device_id": "twin", "rx_timeout_floor_ms": 250.0, "bus_watchdog_ms": 500},
}


class Truth:
    """What the devices and paths delivered, seen by listeners of our own beside the taps."""

    def __init__(self, rig):
        self.lock = threading.Lock()
        self.s = {k: [] for k in ("glove", "ft", "forearm_cmd", "hand_cmd", "erm_cmd", "hand")}
        self.states = []  # the GloveState objects themselves, to check the fields by name
        rig.glove.add_listener(lambda st: (self._add("glove", st.t_host_s, glove_values(st)), self.states.append(st)))
        wp, hp = rig.wrench_path, rig.hand_path
        prev_cycle, prev_cmd, prev_hap = wp.on_cycle, hp.on_command, hp.on_haptics

        def cycle(info):
            prev_cycle(info)
            self._add("forearm_cmd", wp.forearm.last_write_t, tuple(float(x) for x in wp.last_command_deg))

        # every FT300 sample, raw and compensated (the runtime's tare; none here), as the driver delivered it
        rig.ft.add_listener(
            lambda smp: self._add("ft", smp.t_s, ft_values(smp.wrench, rig.compensate_wrench(smp.wrench)))
        )

        def command(t, a):
            prev_cmd(t, a)
            self._add("hand_cmd", t, a)

        def haptics(t, d):
            prev_hap(t, d)
            self._add("erm_cmd", t, d)

        wp.on_cycle, hp.on_command, hp.on_haptics = cycle, command, haptics
        hp.bus.add_listener(
            lambda fb: self._add("hand", fb.t_forces_s, hand_values(fb)) if hand_values(fb) is not None else None
        )

    def _add(self, k, t, v):
        with self.lock:
            self.s[k].append((t, tuple(float(x) for x in v)))

    def window(self, k, rec):
        with self.lock:
            return [(t, v) for t, v in self.s[k] if rec["t_start_s"] <= t <= rec["t_end_s"]]


@pytest.mark.slow
def test_an_episode_recorded_on_the_twin_rig_reads_back_with_the_same_values_and_timestamps(tmp_path):
    with Runtime(rig_config_from_mapping(TWINS, "twins")) as rig:
        # the grace a session uses (record/README.md): on a loaded machine a sample stamped before the save can
        # reach the taps later than the default 50 ms; the truth window would still have it
        cfg = RecorderConfig(out_dir=str(tmp_path / "ds"), task="twin rig", end_grace_s=RecordSession.END_GRACE_S)
        with Recorder(cfg) as rec:
            tap = tap_rig(rec, rig)
            truth = Truth(rig)
            assert wait_for(lambda: all(len(truth.s[k]) > 5 for k in truth.s), 20.0), {
                k: len(v) for k, v in truth.s.items()
            }
            rec.start_episode()
            wait_until(time.monotonic() + 1.5)
            rep = rec.save_episode(success=True)
            tap.remove()
    ds = Dataset(tmp_path / "ds")
    check_replay_buffer_contract(ds.path)
    rec = ds.episodes[0]
    nat = ds.native(0)
    assert set(nat) == set(truth.s)
    for name, st in nat.items():
        sent = truth.window(name, rec)
        assert st.n == len(sent) > 10, name
        np.testing.assert_array_equal(st.t_s, [t for t, _ in sent], err_msg=name)
        flat = np.concatenate([np.asarray(st.values[f.name], float).reshape(st.n, -1) for f in st.schema.fields], 1)
        np.testing.assert_array_equal(flat, np.array([v for _, v in sent]), err_msg=name)
        assert rep.quality["streams"][name]["dropped"] == 0
    states = [st for st in truth.states if rec["t_start_s"] <= st.t_host_s <= rec["t_end_s"]]
    g = nat["glove"].values
    np.testing.assert_array_equal(g["bend_deg"], [st.bend_deg for st in states])
    np.testing.assert_array_equal(g["pinch"], [st.pinch for st in states])
    np.testing.assert_array_equal(g["hall_uv"], [st.hall_uv for st in states])
    np.testing.assert_array_equal(g["erm_applied"], [st.erm_duty for st in states])
    np.testing.assert_array_equal(g["t_device_s"], [st.t_device_s for st in states])
    np.testing.assert_array_equal(nat["ft"].values["wrench_raw"], [v[:6] for _, v in truth.window("ft", rec)])
    np.testing.assert_array_equal(nat["ft"].values["wrench"], [v[6:] for _, v in truth.window("ft", rec)])
    for name in ("glove", "ft"):  # the rate in the report is the one the samples show
        t = [t for t, _ in truth.window(name, rec)]
        assert rep.quality["streams"][name]["rate_hz"] == pytest.approx((len(t) - 1) / (t[-1] - t[0]))
    tab = ds.table(0)
    assert tab["glove_bend_deg"].shape == (rep.steps, 4) and tab["forearm_cmd_goal_deg"].shape == (rep.steps, 4)
    assert rep.steps == pytest.approx(1.5 * 150 / 13, abs=2)
