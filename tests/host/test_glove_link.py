"""GloveLink against a glove speaking the firmware's own link code over a real pty."""

import os
import time

import pytest

from glove_fakes import FirmwareLinkGlove
from glovity.devices.glove.link import GloveLink, GloveLinkConfig
from glovity.errors import DeviceNotFound, ProtocolVersionError
from glovity.protocol import codec


def _wait(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture
def glove():
    g = FirmwareLinkGlove(rate_hz=200)
    g.start()
    yield g
    g.stop()


def test_link_handshakes_and_streams_decoded_state(glove):
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        assert link.glove_id == "test-glove-01"
        assert link.info.proto == (codec.PROTO_MAJOR, codec.PROTO_MINOR)
        s = link.wait_state(1.0)
        assert s is not None and s.imu_ok == (True,) * 6
        assert s.pinch == 0.5 and s.hall_uv == 1650000
        assert s.thumb_bend_deg == 1.0 and s.thumb_rot_deg == -1.0
        assert _wait(lambda: link.stats["states"] >= 40)
        st = link.stats
        assert st["drops"] == 0 and st["gaps"] == 0 and st["crc_errors"] == 0


def test_device_clock_is_unwrapped_across_the_2_30_wrap(glove):
    glove.wrap_offset_us = (1 << 30) - 100_000  # wraps 0.1 s into the stream
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        seen = []
        link.add_listener(lambda s: seen.append(s.t_device_s))
        assert _wait(lambda: len(seen) >= 80)
        assert all(b > a for a, b in zip(seen, seen[1:]))
        assert seen[-1] > (1 << 30) / 1e6  # past the wrap, still increasing


def test_repl_text_between_frames_is_skipped_without_losing_a_frame(glove):
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        assert link.wait_state(1.0)
        glove.text_before_next = b'Traceback (most recent call last):\r\n  File "main.py"\r\nMicroPython v1.28\r\n>>> '
        assert _wait(lambda: link.stats["skipped_bytes"] > 0)
        n = link.stats["states"]
        assert _wait(lambda: link.stats["states"] >= n + 20)
        assert link.stats["gaps"] == 0


def test_corrupt_frames_are_dropped_counted_and_never_delivered(glove):
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        got = []
        link.add_listener(got.append)
        assert link.wait_state(1.0)
        glove.corrupt_next = 5
        assert _wait(lambda: link.stats["drops"] >= 5)
        n = len(got)
        assert _wait(lambda: len(got) >= n + 10)
        st = link.stats
        assert st["gaps"] >= 1 and st["missing_frames"] >= 5
        # The fake streams bend = (n * 10) % 9000 centideg: a corrupted value would break the ramp.
        for s in got:
            assert round(s.bend_deg[0] * 100) % 10 == 0 and s.bend_deg == (s.bend_deg[0],) * 4


def test_glove_with_another_major_version_is_refused_with_the_fix(glove):
    glove.answer_ping = False
    glove.major_override = 2
    link = GloveLink(GloveLinkConfig(port=glove.path, handshake_timeout_s=1.0))
    with pytest.raises(ProtocolVersionError) as e:
        link.connect()
    msg = str(e.value)
    assert "protocol major 2" in msg and "host speaks 1." in msg and "make deploy" in msg and glove.path in msg
    h = link.final_health  # reported through the fault model as a FAULT, with the same message
    assert h.state.value == "fault" and h.unrecovered and h.message == msg and h.losses == 0


def test_haptics_reach_the_firmware_clamped(glove):
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        link.send_haptics([0.0, 0.5, 1.0, 2.0, -1.0])
        assert _wait(lambda: bool(glove.haptics))
        assert glove.haptics[0] == (0, 128, 255, 255, 0)
    # close() turns the ERMs off explicitly
    assert _wait(lambda: glove.haptics[-1] == (0, 0, 0, 0, 0))


def test_stale_when_the_glove_stops_streaming(glove):
    with GloveLink(GloveLinkConfig(port=glove.path, stale_after_s=0.1)) as link:
        assert link.wait_state(1.0) and not link.is_stale()
        glove.stalled = True
        assert _wait(lambda: link.is_stale(), 1.0)
        glove.stalled = False
        assert _wait(lambda: not link.is_stale(), 1.0)


def test_link_reconnects_when_the_port_vanishes_and_returns(tmp_path):
    g1 = FirmwareLinkGlove()
    g1.start()
    alias = tmp_path / "glove"  # like /dev/serial/by-id/...: the name survives re-enumeration
    os.symlink(g1.path, alias)
    link = GloveLink(GloveLinkConfig(port=str(alias), reconnect_interval_s=0.05))
    link.connect()
    g2 = None
    try:
        assert link.wait_state(1.0)
        g1.stop()
        alias.unlink()
        assert _wait(lambda: not link.is_connected, 2.0)
        g2 = FirmwareLinkGlove()
        g2.start()
        os.symlink(g2.path, alias)
        assert _wait(lambda: link.stats["reconnects"] >= 1, 3.0)
        n = link.stats["states"]
        assert _wait(lambda: link.stats["states"] > n + 10, 3.0)
    finally:
        link.close()
        if g2:
            g2.stop()


def test_serial_for_url_loopback_delivers_frames():
    link = GloveLink(GloveLinkConfig(port="loop://", handshake=False))
    link.connect()
    try:
        frame = codec.pack("STATE", 1, {"t_us": 10, "bend_middle": 1234})
        link._ser.write(b"junk" + codec.frame_device(frame))
        s = link.wait_state(1.0)
        assert s is not None and s.bend_deg[1] == 12.34
    finally:
        link.close()


def test_no_glove_plugged_in_names_the_vid_pid_and_the_fix(monkeypatch):
    import serial.tools.list_ports as lp

    monkeypatch.setattr(lp, "comports", lambda: [])
    with pytest.raises(DeviceNotFound) as e:
        GloveLink(GloveLinkConfig()).connect()
    assert "303a:4001" in str(e.value) and "--port" in str(e.value)


def test_unopenable_port_names_the_port():
    with pytest.raises(DeviceNotFound, match="/dev/does-not-exist"):
        GloveLink(GloveLinkConfig(port="/dev/does-not-exist")).connect()


def test_stats_can_be_read_while_the_reader_appends(glove):
    # Regression: stats iterated the arrival deque while the reader thread
    # appended to it ("deque mutated during iteration").
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        assert link.wait_state(1.0)
        deadline = time.monotonic() + 1.0
        n = 0
        while time.monotonic() < deadline:
            assert link.stats["states"] >= 1
            n += 1
        assert n > 10


def test_frames_read_together_mark_all_but_the_newest_superseded(glove):
    # a reader that was late reads several STATE frames at once: only the newest may command a device
    glove.burst = 3
    with GloveLink(GloveLinkConfig(port=glove.path)) as link:
        seen = []
        link.add_listener(lambda s: seen.append((s.seq, s.t_host_s, s.superseded)))
        assert _wait(lambda: len(seen) >= 60)
    groups: dict[float, list] = {}
    for _seq, t, sup in seen:
        groups.setdefault(t, []).append(sup)
    assert all(g[-1] is False for g in groups.values())  # the newest of each read is never superseded
    assert all(all(g[:-1]) for g in groups.values())  # every older one of the same read is
    assert sum(len(g) - 1 for g in groups.values()) >= 20  # and the bursts did come in single reads
