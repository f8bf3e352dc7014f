"""The world twin's channels (tracker, world state, control/faults) and the host's RemoteTracker, on a
WorldTwinHost in this process (no UR twin: these need only the world, the glove and the FT300)."""

import json
import os
import socket
import time

import numpy as np
import pytest

from glovity.devices.tracker.remote import RemoteTracker, RemoteTrackerConfig
from glovity.errors import ConfigError
from glovity.world.channels import ControlClient, WorldStateClient
from glovity.world.host import WorldTwinConfig, WorldTwinHost


def wait_for(pred, timeout_s: float, period_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


@pytest.fixture(scope="module")
def host():
    h = WorldTwinHost(WorldTwinConfig(task="page-flip", devices=("ft300", "glove", "forearm", "rh56")))
    h.start()
    yield h
    h.stop()


def test_start_up_line_lists_every_port_and_channel(host):
    info = json.loads(json.dumps(host.info()))
    assert info["devices"] == ["ft300", "glove", "forearm", "rh56"]
    for dev in ("ft300", "glove", "forearm", "rh56"):
        assert os.path.exists(info[dev]["port"]), dev
    assert info["ur"]["available"] is False
    for ch in ("tracker", "world", "control"):
        assert os.path.exists(info["channels"][ch]), ch
    assert oct(os.stat(info["channels"]["dir"]).st_mode & 0o777) == "0o700"  # local and private
    r = np.array(info["tracker"]["alignment"]["rotation"])
    assert np.allclose(r @ r.T, np.eye(3))


def test_remote_tracker_reads_poses_and_the_clutch_and_goes_stale_when_the_channel_is_quiet(host):
    ctl = ControlClient(host.control_server.path).connect()
    src = RemoteTracker(RemoteTrackerConfig(path=host.tracker.path, stale_after_s=0.1))
    src.connect()
    try:
        host._person.wrist_p = np.array([0.1, 0.2, 0.3])
        host._person.clutch = True
        s = wait_for(
            lambda: (x := src.latest()) is not None and x.clutch and np.allclose(x.position_m, [0.1, 0.2, 0.3]) and x,
            3.0,
        )
        assert s and s.valid and s.clutch is True
        assert not src.is_stale()
        assert 0.0 <= src.latency_s < 0.05
        # the channel goes quiet (a stalled tracker): stale within its stale_after_s, fresh again after
        assert ctl.inject("stall", "tracker")["ok"]
        t0 = time.monotonic()
        assert wait_for(src.is_stale, 1.0)
        assert time.monotonic() - t0 < 0.1 + 0.05
        assert ctl.inject("resume", "tracker")["ok"]
        assert wait_for(lambda: not src.is_stale(), 1.0)
        # tracking lost: samples keep coming, flagged invalid, and count as stale
        assert ctl.inject("invalid", "tracker", duration_s=0.3)["ok"]
        assert wait_for(lambda: src.latest() is not None and not src.latest().valid, 1.0)
        assert src.is_stale()
        assert wait_for(lambda: not src.is_stale(), 1.5)  # valid again by itself after duration_s
    finally:
        host._person.clutch = False
        src.close()
        ctl.close()


def test_remote_tracker_drops_and_counts_a_corrupt_line_and_reconnects(tmp_path):
    path = str(tmp_path / "t.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(1)
    src = RemoteTracker(RemoteTrackerConfig(path=path, reconnect_s=0.05))
    src.connect()
    try:
        srv.settimeout(2.0)
        conn, _ = srv.accept()
        good = {"seq": 1, "t_s": time.monotonic(), "p": [1, 2, 3], "q": [1, 0, 0, 0], "valid": True, "clutch": False}
        conn.sendall(b'{"p": [1, 2]}\nnot json\n' + json.dumps(good).encode() + b"\n")
        assert wait_for(lambda: src.latest() is not None, 2.0)
        assert src.bad_lines == 2 and src.latest().seq == 1
        assert np.allclose(src.latest().position_m, [1, 2, 3])
        conn.close()  # the twin went away: the source reconnects when it is back
        conn, _ = srv.accept()
        assert wait_for(lambda: src.connects == 2, 2.0)  # the client counts after its connect() returns
        conn.close()
    finally:
        src.close()
        srv.close()


def test_remote_tracker_config_names_the_missing_path():
    with pytest.raises(ConfigError, match="tracker.path"):
        RemoteTracker(RemoteTrackerConfig(path=""))


def test_world_state_channel_answers_and_streams_the_task_and_object_poses(host):
    with WorldStateClient(host.world_server.path) as c:
        st = c.get()
        assert st["ok"] and st["task"]["task"] == "page-flip" and "success" in st["task"]
        assert len(st["bodies"]["page_3"]["p"]) == 3 and len(st["bodies"]["page_3"]["q"]) == 4
        assert len(st["ft300_wrench"]) == 6 and st["physics"]["real_time_factor"] > 0
        got = []
        c.subscribe(20.0, got.append)
        assert wait_for(lambda: len(got) >= 5, 3.0)
        times = [g["time_s"] for g in got[:5]]
        assert all(b > a for a, b in zip(times, times[1:]))  # fresh snapshots, simulated time moving
        assert c.request({"get": "nothing"})["ok"] is False


def test_control_channel_unplugs_and_replugs_each_hosted_pty_device(host):
    with ControlClient(host.control_server.path) as c:
        for dev in ("glove", "forearm", "ft300", "rh56"):
            port = host.info()[dev]["port"]
            assert c.inject("unplug", dev)["ok"]
            assert not os.path.exists(port), dev
            assert c.inject("replug", dev)["ok"]
            assert os.path.exists(port), dev  # a stable path: the same name comes back
        bad = c.inject("melt", "glove")
        assert bad["ok"] is False and "unplug" in bad["error"]
        bad = c.inject("stall", "toaster")
        assert bad["ok"] is False and "glove" in bad["error"]
        bad = c.inject("drop", "ur")
        assert bad["ok"] is False and "not hosted" in bad["error"]


def test_injected_faults_reach_the_real_drivers(host):
    from glovity.devices.ft300 import FT300, FT300Config
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig
    from glovity.devices.health import LinkState

    info = host.info()
    with ControlClient(host.control_server.path) as c:
        link = GloveLink(GloveLinkConfig(port=info["glove"]["port"]))
        link.connect()
        try:
            assert wait_for(lambda: link.health.state is LinkState.OK and link.latest() is not None, 5.0)
            c.inject("unplug", "glove", duration_s=0.3)
            assert wait_for(lambda: link.health.state is LinkState.LOST, 2.0)
            assert wait_for(lambda: link.health.state is LinkState.OK, 5.0)  # replugged by itself
        finally:
            link.close()
        with FT300(FT300Config(port=info["ft300"]["port"])) as ft:
            assert ft.wait_sample(3.0) is not None
            c.inject("stall", "ft300", duration_s=0.4)
            assert wait_for(lambda: ft.health.state is not LinkState.OK, 2.0)
            assert wait_for(lambda: ft.health.state is LinkState.OK, 5.0)
            assert c.inject("garbage", "ft300", n_bytes=300)["sent"] == 300
            assert ft.wait_sample(2.0) is not None  # dropped and counted, the stream goes on


def test_the_hosted_glove_keeps_its_configured_rate(host):
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig

    with GloveLink(GloveLinkConfig(port=host.info()["glove"]["port"])) as link:
        assert wait_for(lambda: link.latest() is not None, 5.0)
        rates = []
        for _ in range(3):  # three 1 s windows: a rate is counted over a span (not a wait for a condition)
            n0, t0 = link.stats["states"], time.monotonic()
            time.sleep(1.0)
            rates.append((link.stats["states"] - n0) / (time.monotonic() - t0))
    # The best window: the twin keeps its rate whenever it gets the CPU (the 97 % target over whole trials
    # under the host's load is bench_operator.py's; other jobs on a 2-core CI machine can starve any window).
    assert max(rates) >= 0.97 * host.config.glove_loop_hz, rates


def test_bad_twin_world_settings_name_the_field():
    for kw, field in (
        ({"devices": ("ur", "toaster")}, "devices"),
        ({"operator": "juggle"}, "operator"),
        ({"task": "handover", "operator": "page-flip"}, "operator"),
        ({"glove_loop_hz": 5}, "glove_loop_hz"),
        ({"priority": "urgent"}, "priority"),
    ):
        with pytest.raises(ConfigError, match=field):
            WorldTwinConfig(**kw).validate()


def test_twin_priority_normal_changes_nothing_and_says_what_it_got():
    import os

    from glovity.priority import set_priority

    before = (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))
    got = set_priority("normal")
    assert (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)) == before
    assert got["asked"] == "normal" and got["note"] == "" and got["nice"] == before[1]
