"""GloveLink on the shared fault model, against the glove twin (the real firmware) on a stable path.

One test per fault kind: the port vanishes, the glove stalls, a garbage burst, the glove
returns (rebooted, on the same path); an exclusive port (a second opener is refused with the
first one's PID, the first keeps streaming); a programming error is a FAULT, not a lost port;
replies nobody waits for are dropped, never kept; commands end non-zero when the glove was
lost and did not come back.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from glovity.cli.main import main
from glovity.devices.glove.link import GloveLink, GloveLinkConfig
from glovity.devices.glove.twin import GloveTwin
from glovity.devices.health import LinkState
from glovity.errors import ConfigError, DeviceBusy, DeviceError
from glovity.protocol import codec


def wait_for(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def _time_until(pred, timeout_s=3.0) -> float:
    t0 = time.monotonic()
    assert wait_for(pred, timeout_s)
    return time.monotonic() - t0


@pytest.fixture
def twin():
    t = GloveTwin(motion="rest")
    t.use_stable_path()
    t.start()
    yield t
    t.stop()


def _link(path, **kw):
    return GloveLink(GloveLinkConfig(port=path, reconnect_interval_s=0.05, **kw))


def test_port_that_vanishes_is_reported_lost_with_the_port_within_100_ms_and_recovers_when_it_returns(twin):
    with _link(twin.path) as link:
        assert link.wait_state(1.0) and link.health.state is LinkState.OK
        twin.unplug()
        dt = _time_until(lambda: link.health.state is LinkState.LOST)
        snap = link.health.snapshot()
        assert dt < 0.1 + 0.05, dt  # the pty read fails at once; 50 ms of slack for a loaded machine
        assert twin.path in snap.message and "USB cable" in snap.message and snap.losses == 1
        assert link.is_stale()  # what the hand path reads: ERMs off, hand holds
        twin.replug()  # the glove comes back (rebooted) on the same path
        assert wait_for(lambda: link.health.state is LinkState.OK)
        n = link.stats["states"]
        assert wait_for(lambda: link.stats["states"] > n + 10)
        snap = link.health.snapshot()
        assert snap.recoveries == 1 and twin.boots == 2 and twin.path in snap.last_problem
        assert link.stats["reconnects"] == 1


def test_stalled_glove_goes_stale_naming_the_port_and_recovers_with_the_next_frame(twin):
    with _link(twin.path, stale_after_s=0.1) as link:
        assert link.wait_state(1.0)
        twin.stall(True)
        t0 = time.monotonic()
        assert wait_for(lambda: link.health.state is LinkState.STALE, 1.0)
        assert time.monotonic() - t0 < 0.1 + 0.1
        msg = link.health.snapshot().message
        assert twin.path in msg and "no state frame" in msg
        twin.stall(False)
        assert wait_for(lambda: link.health.state is LinkState.OK, 1.0)
        assert link.health.snapshot().stale_events == 1 and link.health.snapshot().losses == 0


def test_garbage_burst_is_dropped_and_counted_and_the_stream_goes_on(twin):
    with _link(twin.path) as link:
        got = []
        link.add_listener(got.append)
        assert link.wait_state(1.0)
        d0 = link.stats["drops"]
        twin.inject_garbage(5000, seed=3)
        assert wait_for(lambda: link.stats["drops"] > d0)
        n = len(got)
        assert wait_for(lambda: len(got) > n + 20)
        assert link.health.snapshot().losses == 0
        assert all(s.imu_ok == (True,) * 6 for s in got)  # nothing from the garbage was delivered


def test_second_glove_monitor_is_refused_naming_the_first_ones_pid_and_the_first_keeps_streaming(twin):
    with _link(twin.path) as first:
        assert first.wait_state(1.0)
        r = subprocess.run(
            [sys.executable, "-m", "glovity", "glove", "monitor", "--port", twin.path, "--duration-s", "0.5"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 1, r.stdout + r.stderr
        assert f"in use by PID {os.getpid()}" in r.stderr and twin.path in r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        n = first.stats["states"]
        assert wait_for(lambda: first.stats["states"] > n + 10)
        assert first.health.state is LinkState.OK
        with pytest.raises(DeviceBusy, match="already open in this program"):
            _link(twin.path).connect()  # in-process too


def test_programming_error_in_the_reader_is_a_fault_not_a_lost_port(twin, monkeypatch):
    # Regression (issue 10): the read loop caught TypeError and AttributeError as "port lost".
    with _link(twin.path) as link:
        assert link.wait_state(1.0)

        def broken(data):
            raise TypeError("a bug, not the cable")

        monkeypatch.setattr(link._decoder, "feed", broken)
        assert wait_for(lambda: link.health.state is LinkState.FAULT, 2.0)
        snap = link.health.snapshot()
        assert "internal error TypeError" in snap.message and snap.losses == 0
        assert link.stats["reconnects"] == 0


def test_unsolicited_and_late_replies_are_dropped_not_kept(twin):
    # Regression (issue 9): 65,536 unsolicited CONFIG_VALUE frames were all kept (about 37 MB).
    with _link(twin.path) as link:
        assert link.wait_state(1.0)
        n = 5000
        blob = b"".join(
            codec.frame_device(codec.pack("CONFIG_VALUE", i, {"cmd_seq": i, "result": 0}, "x" * 150)) for i in range(n)
        )
        # A pty holds about 4 KB and the twin drops what does not fit: push with backpressure so a
        # loaded machine (a slow reader) does not turn this into a test of the pty's buffer.
        sent = 0
        deadline = time.monotonic() + 60.0
        while sent < len(blob) and time.monotonic() < deadline:
            n_out = twin.port.write(blob[sent : sent + 4096])
            sent += n_out
            if n_out == 0:
                time.sleep(0.001)
        assert sent == len(blob)
        assert wait_for(lambda: link.stats["late_replies"] >= n * 0.95, 30.0)
        st = link.stats
        assert st["pending_replies"] == 0 and len(link._replies) == 0
        assert link.config_get("loop_hz") == 100  # a real request still finds its reply


def test_glove_link_config_refuses_values_that_switch_the_staleness_watch_off():
    with pytest.raises(
        ConfigError, match=r"glove\.stale_after_s: 1000000000.0 is out of range \(allowed: 0.005..2 s\)"
    ):
        GloveLink(GloveLinkConfig(stale_after_s=1e9))
    with pytest.raises(ConfigError, match="glove.command_timeout_s: must be a finite number"):
        GloveLinkConfig(command_timeout_s=float("nan")).validate()
    with pytest.raises(ConfigError, match="glove.reconnect_interval_s"):
        GloveLink(GloveLinkConfig(reconnect_interval_s=0))


def _unplug_after(twin, delay_s, replug_after_s=None):
    """Unplug `delay_s` after the client's first command reached the glove (its handshake: it is
    connected by then, however slowly the command started), and replug after `replug_after_s`."""

    def run():
        first = twin.rig.app.link
        wait_for(lambda: first.rx_frames >= 1, 30.0)
        time.sleep(delay_s)
        twin.unplug()
        if replug_after_s is not None:
            time.sleep(replug_after_s)
            twin.replug()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_monitor_ends_non_zero_naming_the_port_when_the_glove_is_lost_and_not_recovered(twin, capsys):
    th = _unplug_after(twin, 0.5)
    rc = main(["glove", "monitor", "--port", twin.path, "--duration-s", "1.2"])
    th.join()
    err = capsys.readouterr().err
    assert rc == 1
    assert f"glove on {twin.path} lost" in err and "(not recovered)" in err


def test_monitor_ends_zero_when_the_lost_glove_came_back(twin, capsys):
    th = _unplug_after(twin, 0.4, replug_after_s=0.2)
    rc = main(["glove", "monitor", "--port", twin.path, "--duration-s", "1.5"])
    th.join()
    out = capsys.readouterr().out
    assert rc == 0
    assert "lost 1x, recovered 1x" in out


def test_a_command_waiting_for_the_glove_fails_at_once_when_it_is_unplugged(twin):
    twin.stall(True)  # the self-test report will not come: the command is mid-way when the cable goes
    th = _unplug_after(twin, 0.3)
    t0 = time.monotonic()
    with _link(twin.path, handshake=False) as link:
        with pytest.raises(DeviceError, match="lost") as e:
            link.selftest(timeout_s=5.0)
    assert time.monotonic() - t0 < 2.0  # at once, not at the 5 s timeout
    assert twin.path in str(e.value)
    th.join()


def test_haptics_test_unplugged_mid_pulse_ends_non_zero_with_one_line_naming_the_port(twin, capsys):
    th = _unplug_after(twin, 0.5)
    rc = main(["glove", "haptics-test", "--port", twin.path, "--pulse-s", "0.5", "--gap-s", "0.1"])
    th.join()
    err = capsys.readouterr().err
    # one error line (the warning logged when the glove went may precede it, once)
    lines = [line for line in err.splitlines() if line.startswith("glovity: error:")]
    assert rc == 1 and len(lines) == 1, err
    assert "lost" in lines[0] and twin.path in lines[0] and "Traceback" not in err


def test_a_command_right_after_the_reader_dropped_the_lost_port_says_lost_not_merely_not_connected(twin):
    # the bug (a flake of the haptics-test above on a loaded machine): the reader dropped the port before it
    # marked the link LOST, so a command sent in between failed with "glove on ... is not connected", no reason
    with _link(twin.path, handshake=False) as link:
        assert link.wait_state(2.0)
        errors, seen = [], []
        drop = link._drop_port

        def drop_then_send() -> None:  # a command thread that runs the moment the port is gone
            seen.append((link.health.state, link.is_stale()))  # and the hand path, a moment before
            drop()
            try:
                link.send_haptics([0.0] * 5)
            except DeviceError as exc:
                errors.append(str(exc))

        link._drop_port = drop_then_send
        twin.unplug()
        assert wait_for(lambda: errors, 3.0)
        assert f"glove on {twin.path} lost" in errors[0], errors
        assert seen == [(LinkState.LOST, True)]
