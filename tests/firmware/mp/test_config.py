# Config: defaults valid, dotted get/set with validation, save and reload.
from glovefw.config import BAD_ARGUMENT, UNKNOWN_KEY, Config, ConfigError, validate
from glovefw.defaults import DEFAULTS


def _code(fn, *a):
    try:
        fn(*a)
    except ConfigError as e:
        return e.code
    return 0


def test_defaults_are_valid():
    validate(Config().data)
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
    assert _code(c.set_text, "version=2") == BAD_ARGUMENT
    assert c.get_text("fusion") == before


def test_save_and_load_round_trip(tmp="cfg_test.json"):
    c = Config(tmp)
    c.set("loop_hz", 200)
    c.set("hall.h_low_uv", 1234567)
    c.save()
    d = Config(tmp)
    assert d.load()
    assert d.get("loop_hz") == 200 and d.get("hall.h_low_uv") == 1234567
    assert d.get("pins.hall.gpio") == DEFAULTS["pins"]["hall"]["gpio"]


def test_corrupt_saved_config_falls_back_to_defaults(tmp="cfg_bad.json"):
    with open(tmp, "w") as f:
        f.write('{"loop_hz": 5000}')
    c = Config(tmp)
    assert not c.load()
    assert c.load_error and "loop_hz" in c.load_error
    assert c.get("loop_hz") == DEFAULTS["loop_hz"]
