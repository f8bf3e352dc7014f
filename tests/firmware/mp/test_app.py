# The firmware App on emulated hardware: allocation-free loop iteration,
# per-IMU health, commands, ERM watchdog, crash restart, REPL command.
import mptest
from glovefw import wire
from glovefw.link import Link, cobs_encode, crc16
from glovefw_sim.fakes import BufferTx, NullTx, QueueRx
from glovefw_sim.handmodel import NO_NOISE
from glovefw_sim.rig import Rig

_ESC = 27


def host_frame(pack, *args):
    """Host->glove frame bytes as the host would send them (COBS, 0x03/ESC escaped, 0x00)."""
    buf = bytearray(240)
    n = pack(buf, 7, *args)
    c = crc16(buf, n)
    buf[n] = c & 0xFF
    buf[n + 1] = c >> 8
    enc = bytearray(260)
    end = cobs_encode(buf, n + 2, enc, 0)
    out = bytearray()
    for i in range(end):
        b = enc[i]
        if b == 3 or b == _ESC:
            out.append(_ESC)
            out.append(b ^ 32)
        else:
            out.append(b)
    out.append(0)
    return bytes(out)


def decode_frames(data):
    """Device->host frames: list of (type, payload bytearray)."""
    from glovefw.link import cobs_decode

    out = []
    for chunk in bytes(data).split(b"\x00"):
        if not chunk:
            continue
        b = bytearray(chunk)
        m = cobs_decode(b, len(b))
        if m < 6:
            continue
        c = crc16(b, m - 2)
        if b[m - 2] != (c & 0xFF) or b[m - 1] != (c >> 8):
            continue
        out.append((b[1], b[:m]))
    return out


def text_of(frame, fixed_len):
    """Trailing text of a decoded frame (fixed_len = wire.<MSG>_LEN, which includes the CRC)."""
    return bytes(frame[fixed_len - 2 : len(frame) - 2]).decode()


def make(motion="slow_flexion", tx=None, missing=()):
    rx = QueueRx()
    tx = tx if tx is not None else BufferTx()
    rig = Rig(Link(tx, rx), motion=motion, noise=NO_NOISE, missing=missing, collect=False)
    rig.app.on_tick = None  # the test drives the model itself
    return rig, tx, rx


def run(rig, n, now, dt=10000):
    for _ in range(n):
        now += dt
        rig.push(now / 1e6)
        rig.app.step(now)
    return now


def test_full_loop_iteration_allocates_nothing():
    rig, tx, rx = make(tx=NullTx())
    app = rig.app
    now = run(rig, 20, 0)
    clock = [now]

    def it():
        app.step(clock[0])

    for _ in range(30):
        clock[0] += 10000
        rig.push(clock[0] / 1e6)
        mptest.assert_no_alloc(it)
    assert tx.frames >= 50


def test_rest_calibration_iteration_allocates_nothing():
    # a still glove: every rest_s the window closes and the gyro biases are set
    rig, tx, rx = make(motion="rest", tx=NullTx())
    app = rig.app
    app.cfg.set("fusion.flat_anchor", True)  # and a flat hand anchors the thumb rotation
    app.apply_config()
    now = run(rig, 5, 0)
    clock = [now]

    def it():
        app.step(clock[0])

    for _ in range(2 * app.fusion.rest_us // 10000 + 5):
        clock[0] += 10000
        rig.push(clock[0] / 1e6)
        mptest.assert_no_alloc(it)
    assert app.fusion.rest_count >= 2
    assert app.fusion.anchors >= 2  # a flat still hand: the thumb rotation was anchored, heap-locked


def test_pinch_anchor_iteration_allocates_nothing():
    # Hall contact pulls the thumb rotation to the calibrated pinch rotation (and teaches its bias)
    rig, tx, rx = make(motion="pinch", tx=NullTx())
    app = rig.app
    now = run(rig, 5, 0)
    clock = [now]

    def it():
        app.step(clock[0])

    contact = 0
    for _ in range(450):  # 4.5 s: the pinch closes every 3 s
        clock[0] += 10000
        rig.push(clock[0] / 1e6)
        mptest.assert_no_alloc(it)
        if app.fusion.in_pinch:
            contact += 1
    assert contact >= 20 and app.fusion.anchors >= 1


def _fusion_keys(data):
    from glovefw.config import RANGES

    return [k for k in RANGES if k.startswith("fusion.") and "*" not in k]


def test_every_accepted_fusion_setting_runs_the_loop_allocation_free():
    # the config must never crash the glove: each fusion key at the ends of its range (and
    # the lever arms at their maximum) keeps every product a small int, also over a 1 s stall
    from glovefw.config import RANGES, ConfigError

    rig, tx, rx = make(motion="fast_flexion_continuous", tx=NullTx())
    app = rig.app
    clock = [run(rig, 3, 0)]

    def it():
        app.step(clock[0])

    base = app.cfg.data
    tried = 0
    for key in _fusion_keys(base) + ["fusion.imu_distance_m", "fusion.imu_height_m"]:
        if key.endswith("_m"):
            ends = [[RANGES[key + ".*"][1]] * 5]
        else:
            lo, hi = RANGES[key]
            ends = [lo, hi]
        for v in ends:
            old = app.cfg.get(key)
            try:
                app.cfg.set(key, v)
            except ConfigError:
                continue  # refused with a reason (e.g. low above high): nothing to run
            app.apply_config()
            for dt in (10000, 10000, 1000000, 5000, 10000):
                clock[0] += dt
                rig.push(clock[0] / 1e6)
                mptest.assert_no_alloc(it)
            tried += 1
            app.cfg.set(key, old)
    app.apply_config()
    assert tried >= 60


def _rotate_and_pinch(t0):
    def f(t, p):
        c = 0.0 if t < t0 else (1.0 if t > t0 + 1.0 else t - t0)
        p.thumb_rot_deg = 30.0 * c
        p.thumb_bend_deg = 20.0 * c
        p.pinch_mm = 40.0 * (1 - c)

    return f


def _tilted_thumb(t, p):
    p.roll_deg = 40.0
    p.pitch_deg = -40.0
    p.thumb_bend_deg = 20.0
    p.thumb_rot_deg = 10.0 + 5.0 * t


def test_gravity_corrected_thumb_rotation_iteration_allocates_nothing():
    rig, tx, rx = make(motion=_tilted_thumb, tx=NullTx())
    app = rig.app
    now = run(rig, 5, 0)
    clock = [now]

    def it():
        app.step(clock[0])

    used = 0
    for _ in range(40):
        clock[0] += 10000
        rig.push(clock[0] / 1e6)
        mptest.assert_no_alloc(it)
        if app.fusion.rot_rel > 0:
            used += 1
    assert used >= 30  # the gravity branch (isqrt, atan2) ran under heap_lock


def test_loop_with_one_imu_missing_allocates_nothing_except_the_retry_iteration():
    # the missing IMU's transfer is retried every imu_retry_loops loops; that retry raises
    # OSError (exception + traceback allocate), every other iteration runs heap-locked
    rig, tx, rx = make(tx=NullTx(), missing=("ring",))
    app = rig.app
    now = run(rig, 3, 0)
    ring = app.imus[4]
    clock = [now]

    def it():
        app.step(clock[0])

    locked = 0
    retries = 0
    for _ in range(3 * ring.retry_loops + 10):
        clock[0] += 10000
        rig.push(clock[0] / 1e6)
        if not ring.ok and ring.wait == 0:  # this iteration retries the transfer
            e0 = ring.errors
            it()
            assert ring.errors == e0 + 1
            retries += 1
        else:
            mptest.assert_no_alloc(it)
            locked += 1
    assert retries == 3 and locked == 3 * ring.retry_loops + 7
    assert app.imu_ok == 0b101111


def test_haptics_at_full_duty_on_every_motor_stay_within_the_usb_budget():
    rig, tx, rx = make()
    lim = rig.app.cfg.data["erm"]["max_total_duty"]
    assert lim < 5.0
    rx.feed(host_frame(wire.pack_haptics, 255, 255, 255, 255, 255))
    run(rig, 1, 0)
    duties = [p.duty for p in rig.pwms]
    assert lim * 65535 * (1 - 1 / 2000) - 10 <= sum(duties) <= lim * 65535, duties
    assert rig.app.erm.duty == [255] * 5  # the host's command is kept
    # Regression: STATE reported the commanded duties, not the capped ones the motors get.
    tx.take()
    run(rig, 1, 5000)
    states = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_STATE]
    reported = [
        wire.get_state_erm_thumb(states[-1]),
        wire.get_state_erm_index(states[-1]),
        wire.get_state_erm_middle(states[-1]),
        wire.get_state_erm_ring(states[-1]),
        wire.get_state_erm_little(states[-1]),
    ]
    assert reported == [d >> 8 for d in duties] and max(reported) < 255
    rx.feed(host_frame(wire.pack_config_set, b"erm.max_total_duty=5"))
    rx.feed(host_frame(wire.pack_haptics, 255, 255, 255, 255, 255))
    run(rig, 1, 10000)
    assert [p.duty for p in rig.pwms] == [65535] * 5


def test_haptics_command_path_allocates_nothing():
    rig, tx, rx = make(tx=NullTx())
    app = rig.app
    now = run(rig, 5, 0)
    frame = host_frame(wire.pack_haptics, 10, 20, 30, 40, 50)
    clock = [now]

    def it():
        app.step(clock[0])

    for _ in range(10):
        clock[0] += 10000
        rig.push(clock[0] / 1e6)
        rx.feed(frame)
        mptest.assert_no_alloc(it)
    assert app.erm.duty == [10, 20, 30, 40, 50]


def test_missing_imu_clears_its_bit_and_loop_keeps_streaming():
    rig, tx, rx = make(missing=("ring",))
    run(rig, 10, 0)
    assert rig.app.imu_ok == 0b101111
    frames = decode_frames(tx.take())
    states = [f for t, f in frames if t == wire.MSG_STATE]
    assert len(states) == 10
    assert wire.get_state_imu_ok(states[-1]) == 0b101111


def test_imu_that_starts_timing_out_is_flagged_then_recovers():
    rig, tx, rx = make()
    now = run(rig, 5, 0)
    assert rig.app.imu_ok == 63
    rig.imus[3].fail = "timeout"
    now = run(rig, 3, now)
    assert rig.app.imu_ok == 63 & ~(1 << 3)
    rig.imus[3].fail = None
    now = run(rig, 60, now)  # retried after imu_retry_loops
    assert rig.app.imu_ok == 63


def test_erm_watchdog_turns_motors_off_without_haptics():
    rig, tx, rx = make()
    now = run(rig, 2, 0)
    rx.feed(host_frame(wire.pack_haptics, 255, 128, 0, 64, 200))
    now = run(rig, 1, now)
    assert rig.pwms[0].duty > 60000 and rig.pwms[1].duty > 30000
    assert not rig.app.flags & 1
    now = run(rig, 15, now)  # 150 ms: still on
    assert rig.pwms[0].duty > 60000
    now = run(rig, 10, now)  # 250 ms since the command: tripped
    assert [p.duty for p in rig.pwms] == [0, 0, 0, 0, 0]
    assert rig.app.flags & 1


def test_ping_answers_version_with_token():
    rig, tx, rx = make()
    rx.feed(host_frame(wire.pack_ping, 4242))
    run(rig, 1, 0)
    v = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_VERSION]
    assert len(v) == 1
    assert wire.get_version_token(v[0]) == 4242
    assert wire.get_version_proto_major(v[0]) == wire.PROTO_MAJOR


def test_config_set_get_and_invalid_value_leaves_config_unchanged():
    rig, tx, rx = make()
    rx.feed(host_frame(wire.pack_config_set, b"fusion.time_constant_s=0.25"))
    rx.feed(host_frame(wire.pack_config_set, b"fusion.time_constant_s=700"))
    rx.feed(host_frame(wire.pack_config_set, b"fusion.nope=1"))
    rx.feed(host_frame(wire.pack_config_get, b"fusion.time_constant_s"))
    run(rig, 2, 0)
    vals = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_CONFIG_VALUE]
    assert [wire.get_config_value_result(f) for f in vals] == [0, 1, 2, 0]
    assert text_of(vals[3], wire.CONFIG_VALUE_LEN) == "fusion.time_constant_s=0.25"
    assert rig.app.cfg.data["fusion"]["time_constant_s"] == 0.25
    # the weight per step is dt / tau: 10 ms / 0.25 s = 0.04
    assert abs(rig.app.fusion.beta_pt.value(10000) - 0.04 * 32768) <= 2


def test_unknown_command_and_bad_repl_magic_are_refused():
    rig, tx, rx = make()
    rx.feed(host_frame(wire.pack_repl, 1234))
    run(rig, 1, 0)
    acks = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_ACK]
    assert wire.get_ack_result(acks[0]) == 1
    assert not rig.app.stop


def test_repl_command_stops_the_loop_with_motors_off():
    rig, tx, rx = make()
    rig.app.on_tick = rig.on_tick
    rx.feed(host_frame(wire.pack_haptics, 200, 200, 200, 200, 200))
    rx.feed(host_frame(wire.pack_repl, wire.REPL_MAGIC))
    rig.app.run()  # returns because of the REPL command
    assert rig.app.stop
    assert [p.duty for p in rig.pwms] == [0, 0, 0, 0, 0]
    acks = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_ACK]
    assert wire.get_ack_cmd_type(acks[-1]) == wire.MSG_REPL and wire.get_ack_result(acks[-1]) == 0


def test_crash_in_the_loop_logs_turns_motors_off_and_restarts():
    rig, tx, rx = make()
    app = rig.app
    calls = [0]
    seen = []

    def hook(now):
        calls[0] += 1
        seen.append([p.duty for p in rig.pwms])
        if calls[0] == 3:
            raise ValueError("boom")
        if calls[0] == 6:
            rx.feed(host_frame(wire.pack_repl, wire.REPL_MAGIC))

    rx.feed(host_frame(wire.pack_haptics, 100, 100, 100, 100, 100))
    app.on_tick = hook
    app.run()
    assert app.restarts == 1
    assert seen[3] == [0, 0, 0, 0, 0]  # first iteration after the crash: motors off
    frames = decode_frames(tx.take())
    logs = [f for t, f in frames if t == wire.MSG_LOG]
    assert logs and "boom" in text_of(logs[0], wire.LOG_LEN)
    statuses = [f for t, f in frames if t == wire.MSG_STATUS]
    assert wire.get_status_reason(statuses[-1]) == 2
    states = [f for t, f in frames if t == wire.MSG_STATE]
    assert wire.get_state_flags(states[-1]) & 4


def test_keyboard_interrupt_is_not_swallowed_and_motors_go_off():
    rig, tx, rx = make()
    app = rig.app

    def hook(now):
        if app.loops == 3:
            raise KeyboardInterrupt

    rx.feed(host_frame(wire.pack_haptics, 100, 100, 100, 100, 100))
    app.on_tick = hook
    try:
        app.run()
        raise AssertionError("KeyboardInterrupt was swallowed")
    except KeyboardInterrupt:
        pass
    assert app.restarts == 0
    assert [p.duty for p in rig.pwms] == [0, 0, 0, 0, 0]


def test_boot_status_reports_self_test():
    rig, tx, rx = make(missing=("little",))
    rig.app.boot()
    st = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_STATUS]
    assert len(st) == 1
    assert wire.get_status_reason(st[0]) == 0
    assert wire.get_status_imu_present(st[0]) == 0b011111
    assert wire.get_status_imu_sane(st[0]) == 0b011111
    assert wire.get_status_hall_ok(st[0]) == 1
    assert wire.get_status_erm_ok(st[0]) == 0b11111


def test_zero_command_captures_offsets_and_acks_when_done():
    rig, tx, rx = make(motion="rest")
    now = run(rig, 3, 0)
    rx.feed(host_frame(wire.pack_zero))
    now = run(rig, 2, now)
    assert rig.app.flags & 2  # calibrating
    now = run(rig, 60, now)
    acks = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_ACK]
    assert acks and wire.get_ack_cmd_type(acks[-1]) == wire.MSG_ZERO
    assert wire.get_ack_result(acks[-1]) == 0
    assert not rig.app.flags & 2


def test_hall_calibration_derives_thresholds_between_open_and_pinched():
    rig, tx, rx = make(motion="rest")
    model = rig.model
    now = run(rig, 2, 0)
    rx.feed(host_frame(wire.pack_calibrate, 1))
    now = run(rig, 55, now)  # open hand
    model.motion = lambda t, p: setattr(p, "pinch_mm", 0.0)
    rx.feed(host_frame(wire.pack_calibrate, 2))
    now = run(rig, 55, now)
    rx.feed(host_frame(wire.pack_calibrate, 3))
    now = run(rig, 1, now)
    acks = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_ACK]
    assert [wire.get_ack_result(a) for a in acks] == [0, 0, 0]
    open_uv = wire.get_ack_value(acks[0])
    pinched_uv = wire.get_ack_value(acks[1])
    h = rig.app.cfg.data["hall"]
    assert open_uv < h["h_low_uv"] < h["h_high_uv"] < pinched_uv
    assert rig.app.pinch.level == 10000  # still pinched: full pinch with the new thresholds


def test_hall_calibration_takes_the_pinch_rotation_for_the_thumb_anchor():
    rig, tx, rx = make(motion="rest")
    now = run(rig, 2, 0)
    rx.feed(host_frame(wire.pack_calibrate, 1))
    now = run(rig, 55, now)  # open hand
    rig.model.motion = _rotate_and_pinch(rig.t_s + 0.1)  # the thumb turns 30 deg and touches the index
    now = run(rig, 200, now)
    rx.feed(host_frame(wire.pack_calibrate, 2))
    now = run(rig, 55, now)
    rx.feed(host_frame(wire.pack_calibrate, 3))
    now = run(rig, 1, now)
    acks = [f for t, f in decode_frames(tx.take()) if t == wire.MSG_ACK]
    assert [wire.get_ack_result(a) for a in acks] == [0, 0, 0]
    assert abs(rig.app.cfg.data["fusion"]["pinch_rot_deg"] - 30.0) <= 1.5


def test_bus_that_could_not_be_created_reports_its_imus_absent():
    rig, tx, rx = make()
    rig.hw.buses[1] = None
    rig.app.cfg.set("imus.5.bus", 1)  # little finger on the missing second controller
    rig.app.apply_config()
    run(rig, 3, 0)
    assert rig.app.imu_ok == 0b011111
