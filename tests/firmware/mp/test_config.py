# Config: defaults valid, dotted get/set with validation (ranges and what the loop derives),
# per-key loading of a saved file that never raises, a save that survives a power cut at
# any step, and the boot guard that sets a failing saved config aside.
import json
import os

from glovefw import wire
from glovefw.config import Config, ConfigError, check
from glovefw.defaults import DEFAULTS

BAD_ARGUMENT = wire.RESULT_BAD_ARGUMENT
UNKNOWN_KEY = wire.RESULT_UNKNOWN_KEY


def _code(fn, *a):
    try:
        fn(*a)
    except ConfigError as e:
        return e.code
    return 0


def _err(fn, *a):
    try:
        fn(*a)
    except ConfigError as e:
        return e.msg
    return ""


def _exists(p):
    try:
        os.stat(p)
        return True
    except OSError:
        return False


def _rm(*paths):
    for p in paths:
        try:
            os.remove(p)
        except OSError:
            pass


def _write(path, data):
    with open(path, "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def test_defaults_are_valid():
    check(Config().data)
    assert Config().data["loop_hz"] == DEFAULTS["loop_hz"]


def test_dotted_get_and_set_with_list_index():
    c = Config()
    c.set_text("imus.2.addr=87")
    assert c.get("imus.2.addr") == 87
    c.set_text("erm.gain.1=0.5")
    assert c.get("erm.gain") == [1.0, 0.5, 1.0, 1.0, 1.0]
    assert c.get_text("fusion.imu_distance_m.1") == "fusion.imu_distance_m.1=0.045"
    c.set_text("fusion.imu_distance_m.1=0.05")
    assert c.get("fusion.imu_distance_m") == [0.045, 0.05, 0.05, 0.048, 0.039]


def test_invalid_values_are_refused_and_config_unchanged():
    c = Config()
    before = c.get_text("fusion")
    assert _code(c.set_text, "fusion.time_constant_s=0.001") == BAD_ARGUMENT  # below 0.02 s
    assert _code(c.set_text, 'fusion.time_constant_s="x"') == BAD_ARGUMENT
    assert _code(c.set_text, "fusion.time_constant_s=") == BAD_ARGUMENT
    assert _code(c.set_text, "fusion.imu_distance_m.0=0.5") == BAD_ARGUMENT  # lever products must fit
    assert _code(c.set_text, "fusion.flat_anchor=1") == BAD_ARGUMENT  # true/false
    assert _code(c.set_text, "fusion.moving_average_s=1") == BAD_ARGUMENT
    assert _code(c.set_text, "fusion.rate_high_dps=1") == BAD_ARGUMENT  # below rate_low_dps
    assert _code(c.set_text, "imus.3.addr=81") == BAD_ARGUMENT  # clashes with the thumb IMU
    assert _code(c.set_text, "pins.hall.gpio=2") == BAD_ARGUMENT  # GPIO used twice
    assert _code(c.set_text, "fusion.bogus=1") == UNKNOWN_KEY
    assert _code(c.set_text, "imus.9.addr=81") == UNKNOWN_KEY
    # Regression (found by bench_fuzz_glove.py): a superscript digit passed str.isdigit(), then int() raised
    assert _code(c.set_text, "imus.\u00b9.addr=1") == UNKNOWN_KEY
    assert _code(c.set_text, "imus.-1.addr=81") == UNKNOWN_KEY
    assert _code(c.get, "erm.gain.0001") == UNKNOWN_KEY
    assert _code(c.set_text, "version=2") == BAD_ARGUMENT
    assert c.get_text("fusion") == before


def test_value_inside_its_range_that_the_loop_cannot_derive_from_is_refused_naming_the_key():
    # Regression (issue 9): 1e-320 passed the 0..1000 range check, then Fusion.configure raised
    # OverflowError: no reply, a crash-restart loop, and after CONFIG_SAVE a boot loop.
    c = Config()
    before = c.get_text("fusion")
    for text in ("fusion.bias_time_constant_s=1e-320", "fusion.bias_time_constant_s=1e-10"):
        msg = _err(c.set_text, text)
        assert msg.startswith("fusion.bias_time_constant_s"), msg
        assert _code(c.set_text, text) == BAD_ARGUMENT
    assert c.get_text("fusion") == before
    c.set_text("fusion.bias_time_constant_s=0")  # 0 = off stays allowed
    c.set_text("fusion.bias_time_constant_s=20")
    assert c.get("fusion.bias_time_constant_s") == 20.0


def test_values_no_part_of_the_glove_can_hold_are_refused():
    c = Config()
    for text in (
        "loop_hz=1e999",  # inf
        "loop_hz=123456789012345678901234567890",  # a long int
        "erm.gain.0=1e400",
        "pins.erm_thumb.gpio=19",  # USB D-: the link itself
        "pins.erm_ring.gpio=33",  # octal PSRAM
        "pins.hall.gpio=43",  # not an ADC1 pin
        'glove_id="caf\\u00e9"',  # VERSION carries ASCII
        'glove_id="' + "x" * 40 + '"',
        "hall.cal_samples=1000",  # the capture sum would leave the small ints
        "loop_hz=" + "[" * 300 + "]" * 300,  # nested deeper than the parser's stack
        "fusion=[]",
        'imus.2={"name": "index", "bus": 0}',
        "imus=[1,2,3,4,5,6]",
    ):
        assert _code(c.set_text, text) == BAD_ARGUMENT, text
    assert c.data == DEFAULTS


def test_save_and_load_round_trip(tmp="cfg_test.json"):
    _rm(tmp)
    c = Config(tmp)
    c.set("loop_hz", 200)
    c.set("hall.h_low_uv", 1234567)
    c.save()
    d = Config(tmp)
    assert d.load() and d.from_file
    assert d.get("loop_hz") == 200 and d.get("hall.h_low_uv") == 1234567
    assert d.get("pins.hall.gpio") == DEFAULTS["pins"]["hall"]["gpio"]
    assert not _exists(tmp + ".tmp") and not _exists(tmp + ".old")


def test_one_bad_key_costs_only_that_key_and_is_reported_by_name(tmp="cfg_mixed.json"):
    # Regression (issue 10): one bad key discarded the whole file, the Hall calibration with it.
    saved = {
        "loop_hz": 5000,
        "hall": {"h_low_uv": 1700123, "h_high_uv": 2100456, "oversample": "many"},
        "fusion": {"bias_time_constant_s": 1e-320, "time_constant_s": 0.9, "bogus": 1},
        "erm": {"gain": [1.0, 0.5, 1.0, 1.0, 1.0]},
    }
    _write(tmp, json.dumps(saved))
    c = Config(tmp)
    assert c.load()
    assert c.get("hall.h_low_uv") == 1700123 and c.get("hall.h_high_uv") == 2100456  # calibration kept
    assert c.get("fusion.time_constant_s") == 0.9 and c.get("erm.gain.1") == 0.5
    assert c.get("loop_hz") == DEFAULTS["loop_hz"]
    assert c.get("hall.oversample") == DEFAULTS["hall"]["oversample"]
    assert c.get("fusion.bias_time_constant_s") == DEFAULTS["fusion"]["bias_time_constant_s"]
    text = " | ".join(c.load_errors)
    for key in ("loop_hz", "hall.oversample", "fusion.bias_time_constant_s", "fusion.bogus"):
        assert key in text, (key, text)
    assert len(c.load_errors) == 4
    check(c.data)


def test_keys_that_must_change_together_load_in_any_order(tmp="cfg_pair.json"):
    # rate_low 500 alone is refused (above the default rate_high 400): the second pass keeps it
    _write(tmp, '{"fusion": {"rate_low_dps": 500, "rate_high_dps": 600}}')
    c = Config(tmp)
    assert c.load() and not c.load_errors
    assert c.get("fusion.rate_low_dps") == 500 and c.get("fusion.rate_high_dps") == 600


def test_load_never_raises_on_any_file_and_keeps_the_defaults(tmp="cfg_junk.json"):
    files = [
        b"[1, 2, 3]",
        b'"config"',
        b"42",
        b"null",
        b"",
        b"\xff\xfe\x00{",
        b'{"loop_hz": ',
        b"[" * 5000 + b"]" * 5000,
        b'{"fusion": ' + b"[" * 3000 + b"]" * 3000 + b"}",
        b'{"fusion": 5}',
        b'{"imus": [1, 2]}',
        b'{"imus": [1, 2, 3, 4, 5, 6]}',
        b'{"pins": {"hall": {"gpio": {"a": 1}}}}',
        b'{"erm": {"gain": [[[[1]]]], "watchdog_ms": null}}',
        b'{"glove_id": "\\ud800"}',
        b'{"version": 2}',
        b" " * 20000,
    ]
    for data in files:
        _write(tmp, data)
        c = Config(tmp)
        c.load()  # must not raise
        assert c.data == DEFAULTS, data[:30]
        check(c.data)


class PowerCut(Exception):
    """Not an OSError: a cut ends the save, nothing in it may catch and carry on."""


class _CutFile:
    def __init__(self, fs, f):
        self.fs = fs
        self.f = f

    def write(self, data):
        if self.fs.op():
            self.f.write(data[: len(data) // 2])  # half of it reached the flash
            self.f.close()
            raise PowerCut()
        return self.f.write(data)

    def read(self, n=-1):
        return self.f.read(n)

    def close(self):
        try:
            self.f.close()
        except Exception:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


class CutFs:
    """Real files; operation number `cut_at` (a write, rename or remove) is where the power goes.

    no_replace: rename onto an existing file fails, as on FAT (the save's fallback path).
    """

    def __init__(self, cut_at, no_replace=False):
        self.n = 0
        self.cut_at = cut_at
        self.no_replace = no_replace

    def op(self):
        self.n += 1
        return self.n == self.cut_at

    def open(self, path, mode):
        f = open(path, mode)
        return _CutFile(self, f) if "w" in mode else f

    def rename(self, a, b):
        if self.no_replace and _exists(b):
            raise OSError(17)
        if self.op():
            raise PowerCut()
        os.rename(a, b)

    def remove(self, p):
        if self.op():
            raise PowerCut()
        os.remove(p)

    def size(self, p):
        try:
            return os.stat(p)[6]
        except OSError:
            return -1


def _power_cut_at_every_step(tmp, no_replace):
    old = Config(tmp)
    old.set("hall.h_low_uv", 1111111)
    new = Config(tmp)
    new.set("hall.h_low_uv", 2222222)
    seen = []
    k = 1
    while True:
        _rm(tmp, tmp + ".tmp", tmp + ".old")
        old.fs = CutFs(0, no_replace)
        old.save()
        fs = CutFs(k, no_replace)
        new.fs = fs
        cut = False
        try:
            new.save()
        except PowerCut:
            cut = True
        after = Config(tmp, CutFs(0, no_replace))  # the next boot
        after.load()
        got = after.get("hall.h_low_uv")
        assert got in (1111111, 2222222), (k, got, after.load_errors)
        assert not after.load_errors, (k, after.load_errors)
        assert not _exists(tmp + ".tmp") and not _exists(tmp + ".old"), k  # recovery tidied up
        seen.append(got)
        if not cut:
            break
        k += 1
    assert seen[-1] == 2222222 and 1111111 in seen and len(seen) >= 3, seen
    return len(seen) - 1


def test_a_power_cut_at_any_step_of_save_leaves_the_old_or_the_new_file(tmp="cfg_cut.json"):
    # Regression (issue 10): save() removed the old file before renaming the new one.
    assert _power_cut_at_every_step(tmp, False) >= 2


def test_a_power_cut_at_any_step_of_the_fallback_save_leaves_the_old_or_the_new_file(tmp="cfg_cut_fat.json"):
    assert _power_cut_at_every_step(tmp, True) >= 4


def test_load_recovers_a_new_file_whose_rename_the_power_cut_interrupted(tmp="cfg_rec.json"):
    # the old file already moved aside (FAT path), the new one complete as .tmp
    _rm(tmp, tmp + ".tmp", tmp + ".old")
    c = Config(tmp)
    c.set("loop_hz", 50)
    _write(tmp + ".tmp", json.dumps(c.data))
    _write(tmp + ".old", json.dumps(DEFAULTS))
    d = Config(tmp)
    assert d.load() and d.get("loop_hz") == 50
    assert _exists(tmp) and not _exists(tmp + ".tmp") and not _exists(tmp + ".old")


def test_set_aside_renames_the_file_and_keeps_the_hall_calibration(tmp="cfg_aside.json"):
    _rm(tmp, tmp + ".bad")
    c = Config(tmp)
    c.set("hall.h_low_uv", 1500000)
    c.set("hall.h_high_uv", 2500000)
    c.set("loop_hz", 50)
    c.save()
    c = Config(tmp)
    c.load()
    msg = c.set_aside("the loop crashed 3 times")
    assert tmp + ".bad" in msg and "Hall calibration kept" in msg
    assert not _exists(tmp) and _exists(tmp + ".bad")
    assert c.get("loop_hz") == DEFAULTS["loop_hz"] and c.get("hall.h_low_uv") == 1500000
    assert not c.from_file


def test_boot_guard_sets_the_saved_config_aside_after_two_boots_that_never_got_stable(tmp="cfg_boot.json"):
    _rm(tmp, tmp + ".bad", tmp + ".boots")
    c = Config(tmp)
    c.set("loop_hz", 50)
    c.save()
    for _ in range(2):  # two boots that reset before boot_ok()
        b = Config(tmp)
        b.load()
        assert b.boot_begin() is None and b.get("loop_hz") == 50
    b = Config(tmp)
    b.load()
    msg = b.boot_begin()
    assert msg and "set aside" in msg and b.get("loop_hz") == DEFAULTS["loop_hz"]
    assert _exists(tmp + ".bad") and not _exists(tmp)
    # a boot that reaches boot_ok() resets the count
    c.save()
    for _ in range(4):
        b = Config(tmp)
        b.load()
        assert b.boot_begin() is None
        b.boot_ok()
    assert not _exists(tmp + ".boots") and b.get("loop_hz") == 50
