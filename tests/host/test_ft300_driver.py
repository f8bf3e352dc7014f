"""FT300 driver against the twin through real pseudo-terminals, including every injected fault."""

import time

import numpy as np
import pytest
import serial

from glovity.devices.ft300 import codec
from glovity.devices.ft300.driver import FT300, FT300Config
from glovity.devices.ft300.twin import FT300Twin
from glovity.devices.twinport import PtyPort
from glovity.errors import DeviceError, DeviceNotFound, StaleStream

POISON = (-123.45, 222.22, -77.77, 11.111, -22.222, 3.333)


def ramp(t):
    """Known, always-changing values: every frame differs, none equals POISON."""
    k = (t * 100.0) % 500.0
    return [k / 10.0, -k / 20.0, 5.0, 0.001 * k, 0.5, -0.25]


def wait_until(cond, timeout_s=2.0, step_s=0.005):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


class Recorder:
    def __init__(self):
        self.samples = []

    def __call__(self, s):
        self.samples.append(s)

    def values(self):
        return [tuple(float(v) for v in s.wrench) for s in self.samples]


@pytest.fixture
def twin():
    t = FT300Twin(wrench_fn=ramp, streaming=True)
    with t:
        yield t
    assert t.error is None


def connect(twin, **kw):
    return FT300(FT300Config(port=twin.path, **kw))


def test_connect_jams_a_running_stream_identifies_and_streams_at_100_hz(twin):
    with connect(twin) as ft:
        assert twin.jams_received == 1
        assert (ft.serial_number, ft.firmware, ft.production_year) == ("TWN-0001", "FTS-3.0.1", 2026)
        assert ft.wait_sample(0.5) is not None
        time.sleep(1.0)
        st = ft.stats
        assert 60 < st["rate_hz"] < 140
        assert st["crc_errors"] == 0 and st["restarts"] == 0 and not st["stale"]
        assert twin.stream_starts == 1


def test_connect_to_a_quiet_sensor_needs_no_jam_and_close_stops_the_stream():
    twin = FT300Twin(wrench_fn=ramp, streaming=False)
    with twin:
        with connect(twin) as ft:
            assert ft.wait_sample(0.5) is not None
            assert twin.jams_received == 0 and twin.streaming
        assert wait_until(lambda: not twin.streaming, 1.0), "close() must leave the sensor in Modbus mode"
        ft.close()  # idempotent


def test_every_valid_frame_reaches_listeners_in_order_with_sequence_numbers(twin):
    rec = Recorder()
    with connect(twin) as ft:
        ft.add_listener(rec)
        assert wait_until(lambda: len(rec.samples) >= 30, timeout_s=5.0)
    n = ft.stats["frames"]  # after close: no frame can arrive between this count and the last sample
    assert len(rec.samples) >= 30
    seqs = [s.seq for s in rec.samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert seqs[-1] <= n
    times = [s.t_s for s in rec.samples]
    assert times == sorted(times)
    sent = set(twin.sent_wrenches)
    assert all(v in sent for v in rec.values())


def test_frames_with_bad_crc_are_counted_and_their_values_never_used(twin):
    rec = Recorder()
    with connect(twin) as ft:
        ft.add_listener(rec)
        assert ft.wait_sample(0.5) is not None
        crc0 = ft.stats["crc_errors"]
        twin.inject_bad_crc(5, poison=POISON)
        assert wait_until(lambda: twin.bad_frames_sent == 5)
        time.sleep(0.1)
        st = ft.stats
        latest = ft.latest()
    assert st["crc_errors"] - crc0 == 5
    poison = codec.counts_to_wrench(codec.wrench_to_counts(POISON))
    assert poison not in rec.values()
    assert twin.poison_wrenches == [poison] * 5
    assert all(v in set(twin.sent_wrenches) for v in rec.values())
    assert tuple(latest.wrench) in set(twin.sent_wrenches)


def test_dropped_bytes_cost_frames_but_never_corrupt_values_and_the_stream_resyncs(twin):
    rec = Recorder()
    with connect(twin) as ft:
        ft.add_listener(rec)
        assert ft.wait_sample(0.5) is not None
        for n, offset in ((1, 0), (3, 5), (7, 13), (2, 15)):
            twin.inject_drop_bytes(n, offset=offset)
            time.sleep(0.05)
        frames_before = ft.stats["frames"]
        time.sleep(0.3)
        st = ft.stats
    assert twin.bytes_dropped == 13
    assert st["crc_errors"] >= 3 and st["dropped_bytes"] > 0 and st["resyncs"] > 0
    assert st["frames"] - frames_before >= 15  # recovered: frames keep coming
    sent = set(twin.sent_wrenches)
    assert all(v in sent for v in rec.values())


def test_short_stall_is_seen_as_stale_within_budget_and_recovers_without_restart(twin):
    with connect(twin, stale_after_s=0.05, restart_after_s=1.0) as ft:
        assert ft.wait_sample(0.5) is not None
        assert not ft.is_stale()
        twin.stall(0.4)
        t_stall = time.monotonic()
        assert wait_until(ft.is_stale, 0.3, step_s=0.002)
        detected = time.monotonic()
        last = ft.latest()
        # last frame came at most one frame period before the stall; stale = 50 ms after it
        assert detected - t_stall < 0.05 + 0.1
        assert detected - last.t_s >= 0.05
        with pytest.raises(StaleStream, match="stale"):
            ft.require_fresh()
        assert wait_until(lambda: not ft.is_stale(), 1.0)
        assert ft.stats["restarts"] == 0
        assert ft.require_fresh().seq > last.seq


def test_stream_that_needs_a_restart_is_jammed_and_restarted_and_recovers(twin):
    with connect(twin, restart_after_s=0.2) as ft:
        assert ft.wait_sample(0.5) is not None
        starts = twin.stream_starts
        twin.stall(until_restart=True)
        assert wait_until(ft.is_stale, 0.5)
        assert ft.wait_sample(0.1) is None
        assert wait_until(lambda: ft.stats["restarts"] >= 1 and not ft.is_stale(), 2.0)
        assert twin.stream_starts > starts and twin.jams_received >= 2
        assert ft.wait_sample(0.5) is not None


def test_dead_stream_keeps_being_restarted_until_the_sensor_comes_back(twin):
    with connect(twin, restart_after_s=0.15) as ft:
        assert ft.wait_sample(0.5) is not None
        twin.stall()  # silent even after a restart
        assert wait_until(lambda: ft.stats["restarts"] >= 2, 2.0)
        assert ft.is_stale()
        twin.resume()
        assert wait_until(lambda: not ft.is_stale(), 1.0)
        assert ft.stats["rate_hz"] > 0


def test_saturated_frames_are_flagged_and_counted(twin):
    with connect(twin) as ft:
        assert ft.wait_sample(0.5) is not None
        twin.set_saturation(True)
        time.sleep(0.1)
        s = ft.wait_sample(0.5)
        assert s.saturated
        assert np.abs(s.wrench) == pytest.approx([300, 300, 300, 30, 30, 30])
        twin.set_saturation(False)
        time.sleep(0.1)
        s = ft.wait_sample(0.5)
        assert not s.saturated
        assert ft.stats["saturated_frames"] >= 1


def test_twin_does_not_answer_modbus_while_streaming(twin):
    with serial.Serial(twin.path, 19200, timeout=0.01) as ser:
        time.sleep(0.05)
        ser.reset_input_buffer()
        ser.write(codec.read_holding_request(codec.REG_FIRMWARE, 1))
        buf = bytearray()
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            buf += ser.read(64)
    parser = codec.StreamParser()
    parser.feed(bytes(buf))
    assert parser.frames >= 10
    # everything that came back parses as stream frames (allowing one partial frame at the start)
    assert parser.dropped_bytes < codec.FRAME_LEN and parser.crc_errors <= 1
    assert twin.requests_ignored_while_streaming >= 1 and twin.modbus_requests == 0


def test_twin_satisfies_the_ros_driver_start_up_sequence(twin):
    """Raw bytes as the ROS driver sends them: listen, jam, wait, read 500 (first char 'F'), info, start."""

    def read_for(ser, s):
        out = bytearray()
        t_end = time.monotonic() + s
        while time.monotonic() < t_end:
            out += ser.read(256)
        return bytes(out)

    def fc03(ser, reg, n_regs):
        ser.reset_input_buffer()
        ser.write(codec.read_holding_request(reg, n_regs))
        reply, t_end = b"", time.monotonic() + 2.0  # wait for the whole reply (a loaded host is slow)
        while len(reply) < codec.read_reply_len(n_regs) and time.monotonic() < t_end:
            reply += ser.read(256)
        return codec.parse_read_reply(reply, n_regs)

    with serial.Serial(twin.path, 19200, timeout=0.004) as ser:
        assert len(read_for(ser, 0.02)) > 0  # 5 x 4 ms listen: a stream is running
        ser.write(b"\xff" * 50)  # one jam burst
        while read_for(ser, 0.08):  # until 80 ms pass without a byte
            pass
        time.sleep(0.1)
        assert fc03(ser, 500, 1)[0] >> 8 == ord("F")
        assert codec.decode_firmware(fc03(ser, 500, 3)) == "FTS-3.0.1"
        assert fc03(ser, 514, 1) == [2026]
        assert codec.decode_serial(fc03(ser, 510, 4)) == "TWN-0001"
        forces = fc03(ser, 180, 6)  # Modbus registers carry the wrench too
        assert len(forces) == 6
        ser.reset_input_buffer()
        ser.write(bytes.fromhex("09 10 01 9A 00 01 02 02 00 CD CA"))
        time.sleep(0.005)
        data = read_for(ser, 0.2)
    assert data[:8] == bytes.fromhex("09 10 01 9A 00 01 21 52")  # the exact 8-byte echo
    parser = codec.StreamParser()
    assert len(parser.feed(data[8:])) >= 10 and parser.dropped_bytes == 0


def test_twin_answers_unknown_registers_with_a_modbus_exception():
    twin = FT300Twin()
    with twin, serial.Serial(twin.path, 19200, timeout=0.2) as ser:
        ser.write(codec.read_holding_request(300, 2))
        reply = ser.read(5)
    with pytest.raises(codec.CodecError, match="exception code 2"):
        codec.parse_read_reply(reply, 2)


def test_a_device_that_is_not_an_ft300_is_refused_naming_register_500():
    twin = FT300Twin(firmware="XTS-1.0.0")
    with twin:
        with pytest.raises(DeviceNotFound, match="register 500"):
            FT300(FT300Config(port=twin.path)).connect()


def test_a_silent_port_fails_fast_naming_the_port_and_the_fix():
    port = PtyPort()
    path = port.open()
    try:
        ft = FT300(FT300Config(port=path, reply_timeout_s=0.05, modbus_retries=1))
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match=path) as exc:
            ft.connect()
        assert time.monotonic() - t0 < 2.0
        assert "wiring" in str(exc.value)
        assert ft.is_stale()
    finally:
        port.close()


def test_missing_port_is_reported_with_the_fix():
    with pytest.raises(DeviceNotFound, match="/dev/does-not-exist.*--port"):
        FT300(FT300Config(port="/dev/does-not-exist")).connect()


def test_constructor_does_no_io_and_stale_before_connect():
    ft = FT300(FT300Config(port="/dev/does-not-exist"))
    assert ft.latest() is None and ft.is_stale()
    ft.close()


def test_cli_twin_prints_its_settings_and_monitor_reads_it_as_json(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", "ft300", "--serial", "CLI-0042", "--wrench", "1,2,3,0.1,0.2,0.3"],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        info = json.loads(proc.stdout.readline())
        assert info["device"] == "ft300" and info["baud"] == 19200 and info["slave_id"] == 9
        assert info["serial"] == "CLI-0042"
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "glovity",
                "ft",
                "monitor",
                "--port",
                info["port"],
                "--json",
                "--duration-s",
                "0.6",
                "--print-hz",
                "5",
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=20,
        )
        assert out.returncode == 0, out.stderr
        recs = [json.loads(line) for line in out.stdout.splitlines()]
        assert len(recs) >= 2
        assert recs[-1]["raw"] == pytest.approx([1, 2, 3, 0.1, 0.2, 0.3])
        assert recs[-1]["compensated"] is None  # no tare saved for this serial
        assert recs[-1]["frames"] > 10 and recs[-1]["stale"] is False
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5) == 130  # Ctrl-C exits 130 everywhere


def _drain(port: PtyPort) -> bytes:
    """Every byte a client wrote to this pty so far."""
    out = b""
    while chunk := port.read(0.0):
        out += chunk
    return out


def test_without_a_port_the_ft300_is_found_by_its_assigned_adapter_and_no_other_adapter_gets_a_byte(monkeypatch):
    """Regression (issue 9): auto-detection wrote Modbus requests to every FTDI adapter, the U2D2 included."""
    from types import SimpleNamespace

    import serial.tools.list_ports as lp

    from glovity.devices import usb

    ft = FT300Twin()
    u2d2, rh56 = PtyPort(), PtyPort()
    with ft:
        try:
            adapters = [
                SimpleNamespace(device=u2d2.open(), vid=0x0403, pid=0x6014, serial_number="U2D2A"),
                SimpleNamespace(device=ft.path, vid=0x0403, pid=0x6001, serial_number="FT300B"),
                SimpleNamespace(device=rh56.open(), vid=0x0403, pid=0x6001, serial_number="RH56C"),
            ]
            monkeypatch.setattr(lp, "comports", lambda: list(adapters))
            with pytest.raises(DeviceNotFound, match="more than one adapter could be the Robotiq FT300") as exc:
                FT300(FT300Config()).connect()
            assert "glovity ports --assign" in str(exc.value)
            assert ft.modbus_requests == 0
            usb.save_assignments({"ft300": {"serial": "FT300B"}, "forearm": {"serial": "U2D2A"}})
            with FT300(FT300Config()) as drv:
                assert drv.port == ft.path and drv.serial_number == "TWN-0001"
                assert drv.wait_sample(1.0) is not None
            assert _drain(u2d2) == b"" and _drain(rh56) == b""
        finally:
            u2d2.close()
            rh56.close()


def test_bytes_that_are_not_ft300_frames_are_refused_and_nothing_is_written_to_that_port():
    import threading

    port = PtyPort()
    path = port.open()
    stop = threading.Event()

    def babble():  # another device talking on the line (not FT300 frames)
        while not stop.is_set():
            port.write(bytes(range(1, 200)))
            stop.wait(0.003)

    t = threading.Thread(target=babble, daemon=True)
    t.start()
    try:
        with pytest.raises(DeviceNotFound, match="no FT300 stream frame.*nothing was sent") as exc:
            FT300(FT300Config(port=path)).connect()
        assert path in str(exc.value)
        stop.set()
        t.join()
        assert _drain(port) == b""
    finally:
        stop.set()
        port.close()
