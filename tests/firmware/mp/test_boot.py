# firmware/main.py and App against saved configs that used to kill the glove: a value the
# loop cannot derive from, a start-up that raises, a loop that keeps crashing. The glove
# always ends up streaming, on the good keys or on its defaults, and says why in LOG frames.
import json
import os

import main as entry  # firmware/main.py, the source the glove runs at boot
from glovefw import wire
from glovefw.board import Hardware
from glovefw.config import Config
from glovefw.defaults import DEFAULTS
from glovefw.link import Link
from glovefw_sim.fakes import BufferTx, FakeADC, FakeI2C, FakeJY61P, FakePWM, QueueRx
from test_app import decode_frames, host_frame, make, run, text_of


def _rm(*paths):
    for p in paths:
        try:
            os.remove(p)
        except OSError:
            pass


def _exists(p):
    try:
        os.stat(p)
        return True
    except OSError:
        return False


class FakeBoard:
    """glovefw.board for main(): fake hardware; build() raises while `fails(cfg)` holds."""

    def __init__(self, fails=None):
        self.fails = fails
        self.builds = 0

    def boot_button_held(self):
        return False

    def build(self, cfg):
        self.builds += 1
        if self.fails is not None and self.fails(cfg):
            raise OSError(5)  # e.g. a PWM on a pin that cannot drive one
        buses = [FakeI2C(), FakeI2C()]
        for m in cfg["imus"]:
            buses[m["bus"]].add(FakeJY61P(m["addr"]))
        return Hardware(buses, FakeADC(), [FakePWM() for _ in range(5)])


def _save(path, **over):
    c = Config(path)
    for k in over:
        c.set(k.replace("__", "."), over[k])
    c.save()


def _logs(tx):
    return [text_of(f, wire.LOG_LEN) for t, f in decode_frames(tx.take()) if t == wire.MSG_LOG]


def test_start_up_that_raises_on_a_saved_config_sets_it_aside_and_boots_on_defaults(tmp="boot_raise.json"):
    _rm(tmp, tmp + ".bad", tmp + ".boots")
    _save(tmp, pins__erm_thumb__gpio=9, hall__h_low_uv=1500000, hall__h_high_uv=2500000)
    board = FakeBoard(fails=lambda cfg: cfg["pins"]["erm_thumb"]["gpio"] == 9)
    tx = BufferTx()
    app = entry.main(tmp, board=board, link=Link(tx, QueueRx()), run=False)
    assert board.builds == 2 and app is not None
    assert app.cfg.get("pins.erm_thumb.gpio") == DEFAULTS["pins"]["erm_thumb"]["gpio"]
    assert app.cfg.get("hall.h_low_uv") == 1500000 and app.cfg.get("hall.h_high_uv") == 2500000
    assert _exists(tmp + ".bad") and not _exists(tmp)
    frames = decode_frames(tx.data)
    logs = _logs(tx)
    assert any("set aside" in line and "OSError" in line for line in logs), logs
    assert [wire.get_status_reason(f) for t, f in frames if t == wire.MSG_STATUS] == [wire.REASON_BOOT]
    # and the next boot, with the file set aside, is a plain one
    app2 = entry.main(tmp, board=FakeBoard(), link=Link(BufferTx(), QueueRx()), run=False)
    assert app2.cfg.get("hall.h_low_uv") == DEFAULTS["hall"]["h_low_uv"] and not app2.cfg.load_errors


def test_saved_value_the_loop_cannot_derive_from_costs_that_key_not_the_boot(tmp="boot_1e320.json"):
    # Regression (issue 9): CONFIG_SAVE after fusion.bias_time_constant_s=1e-320 crashed every boot.
    _rm(tmp, tmp + ".bad", tmp + ".boots")
    c = Config(tmp)
    c.set("hall.h_low_uv", 1600000)
    c.data["fusion"]["bias_time_constant_s"] = 1e-320  # as the old firmware saved it
    c.save()
    tx = BufferTx()
    app = entry.main(tmp, board=FakeBoard(), link=Link(tx, QueueRx()), run=False)
    logs = _logs(tx)
    assert any("fusion.bias_time_constant_s" in line for line in logs), logs
    assert app.cfg.get("hall.h_low_uv") == 1600000
    assert app.cfg.get("fusion.bias_time_constant_s") == DEFAULTS["fusion"]["bias_time_constant_s"]
    now = 0
    for _ in range(5):
        now += 10000
        app.step(now)
    assert len([f for t, f in decode_frames(tx.take()) if t == wire.MSG_STATE]) == 5


def test_config_set_the_loop_cannot_hold_is_refused_with_a_result_and_saving_keeps_the_glove_bootable():
    rig, tx, rx = make()
    rx.feed(host_frame(wire.pack_config_set, b"fusion.bias_time_constant_s=1e-320"))
    rx.feed(host_frame(wire.pack_config_save))
    run(rig, 3, 0)
    frames = decode_frames(tx.take())
    vals = [f for t, f in frames if t == wire.MSG_CONFIG_VALUE]
    assert [wire.get_config_value_result(f) for f in vals] == [wire.RESULT_BAD_ARGUMENT]
    assert text_of(vals[0], wire.CONFIG_VALUE_LEN).startswith("fusion.bias_time_constant_s")
    assert len([f for t, f in frames if t == wire.MSG_STATE]) == 3  # the loop kept streaming
    acks = [f for t, f in frames if t == wire.MSG_ACK]
    assert wire.get_ack_result(acks[0]) == wire.RESULT_OK
    with open(rig.cfg.path) as f:
        assert json.load(f)["fusion"]["bias_time_constant_s"] == DEFAULTS["fusion"]["bias_time_constant_s"]


def test_a_loop_that_keeps_crashing_on_the_saved_config_sets_it_aside_and_streams_on_defaults(tmp="boot_crash.json"):
    _rm(tmp, tmp + ".bad", tmp + ".boots")
    _save(tmp, loop_hz=50, hall__h_low_uv=1400000, hall__h_high_uv=2400000)
    tx = BufferTx()
    rx = QueueRx()
    app = entry.main(tmp, board=FakeBoard(), link=Link(tx, rx), run=False)
    assert app.cfg.from_file and app.cfg.get("loop_hz") == 50
    seen = [0]

    def hook(now):  # a loop that crashes whenever it runs on the saved loop rate
        if app.cfg.data["loop_hz"] == 50:
            raise ValueError("crash on the saved config")
        seen[0] += 1
        if seen[0] == 5:
            rx.feed(host_frame(wire.pack_repl, wire.REPL_MAGIC))

    app.on_tick = hook
    app.run()
    assert app.restarts == 3 and seen[0] >= 5
    assert app.cfg.get("loop_hz") == DEFAULTS["loop_hz"] and app.cfg.get("hall.h_low_uv") == 1400000
    assert _exists(tmp + ".bad")
    assert any("set aside" in line and "crashed 3 times" in line for line in _logs(tx))
