"""Bad input to the hand path's domain: each refused with one message naming the (dotted) key, the
value and the allowed range, before anything is written to a hand. (The command-line flags are
parsed by cli/_args.py; these are the checks behind them: config files, dataclasses built
directly, the driver's settings and the twin's constructor.)"""

import json
import math

import pytest

from glovity.config import from_mapping, load
from glovity.devices.rh56.bus import HandBusConfig
from glovity.devices.rh56.driver import RH56Config
from glovity.devices.rh56.twin import RH56Twin
from glovity.errors import ConfigError
from glovity.paths.hand_path import HandPathConfig
from glovity.paths.haptics import HapticsConfig
from glovity.paths.retarget import LowPass, RetargetCalibration, load_calibration, save_calibration

# (what, build, the message it must give): the table of the closing note.
BAD = [
    # Regression: -5 was clamped to 0 and written to the hand, which kept it (haptics dead in later runs).
    ("force_threshold_g -5", lambda: from_mapping(HandPathConfig, {"force_threshold_g": -5}),
     "force_threshold_g: -5 is out of range (allowed: 1..1000 g)"),
    ("force_threshold_g 2000", lambda: from_mapping(HandPathConfig, {"force_threshold_g": 2000}),
     "force_threshold_g: 2000 is out of range (allowed: 1..1000 g)"),
    ("force_threshold_g below the dead zone", lambda: from_mapping(HandPathConfig, {"force_threshold_g": 30}),
     "force_threshold_g: 30 g is not above haptics.dead_zone_g (40 g): the fingers would stop before any force "
     "reaches the ERMs"),
    ("speed 0", lambda: from_mapping(HandPathConfig, {"speed": 0}), "speed: 0 is out of range (allowed: 1..1000)"),
    ("glove_stale_s 1e9", lambda: from_mapping(HandPathConfig, {"glove_stale_s": 1e9}),
     "glove_stale_s: 1000000000.0 is out of range (allowed: 0.01..1 s)"),
    ("hand_stale_s NaN", lambda: from_mapping(HandPathConfig, {"hand_stale_s": math.nan}),
     "hand_stale_s: must be a finite number, got nan"),
    ("haptics_rate_hz 20", lambda: from_mapping(HandPathConfig, {"haptics_rate_hz": 20}),
     "haptics_rate_hz: 20.0 is out of range (allowed: 50..1000 Hz)"),
    ("cutoff_hz 0", lambda: from_mapping(HandPathConfig, {"cutoff_hz": 0}),
     "cutoff_hz: 0.0 is out of range (allowed: 0.5..100 Hz)"),
    ("haptics.max_duty 5", lambda: from_mapping(HandPathConfig, {"haptics": {"max_duty": 5}}),
     "haptics.max_duty: 5.0 is out of range (allowed: 0..1)"),
    ("haptics.min_duty -1", lambda: from_mapping(HandPathConfig, {"haptics": {"min_duty": -1}}),
     "haptics.min_duty: -1.0 is out of range (allowed: 0..1)"),
    ("haptics.dead_zone_g inf", lambda: from_mapping(HandPathConfig, {"haptics": {"dead_zone_g": math.inf}}),
     "haptics.dead_zone_g: must be a finite number, got inf"),
    ("bus.ramp_s 60", lambda: from_mapping(HandPathConfig, {"bus": {"ramp_s": 60}}),
     "bus.ramp_s: 60.0 is out of range (allowed: 0..10 s)"),
    ("bus.max_consecutive_failures 0", lambda: from_mapping(HandPathConfig, {"bus": {"max_consecutive_failures": 0}}),
     "bus.max_consecutive_failures: 0 is out of range (allowed: 1..50)"),
    ("bus.read_pattern without error", lambda: from_mapping(HandPathConfig, {"bus": {"read_pattern": ["forces"]}}),
     "bus.read_pattern: must include 'error' (faults are only seen there)"),
    ("built directly", lambda: HandPathConfig(haptics=HapticsConfig(max_duty=2.0)),
     "haptics.max_duty: 2.0 is out of range (allowed: 0..1)"),
    ("RH56Config hand_id 999", lambda: RH56Config(hand_id=999), "hand_id: 999 is out of range (allowed: 1..254)"),
    ("RH56Config hand_id 0", lambda: from_mapping(RH56Config, {"hand_id": 0}),
     "hand_id: 0 is out of range (allowed: 1..254)"),
    ("RH56Config baud 9600", lambda: RH56Config(baud=9600),
     "baud: 9600 is not one the RH56 supports (19200, 57600, 115200)"),
    ("RH56Config timeout_s 30", lambda: RH56Config(timeout_s=30),
     "timeout_s: 30 is out of range (allowed: 0.005..0.5 s)"),
    ("RH56Config retries -1", lambda: RH56Config(retries=-1), "retries: -1 is out of range (allowed: 0..5)"),
    # Regression: `twin rh56 --hand-id 999` was a ValueError traceback (bytearray byte must be in range).
    ("twin hand_id 999", lambda: RH56Twin(hand_id=999), "hand_id: 999 is out of range (allowed: 1..254)"),
    ("twin hand_id 0", lambda: RH56Twin(hand_id=0), "hand_id: 0 is out of range (allowed: 1..254)"),
    ("twin baud 5", lambda: RH56Twin(baud=5), "baud: 5 is not one the RH56 supports"),
    ("twin baud_register 1003", lambda: RH56Twin(baud_register=1003), "baud_register: 1003 must be 1001 or 1002"),
    ("twin processing_s -1", lambda: RH56Twin(processing_s=-1), "processing_s: -1 is out of range (allowed: 0..1 s)"),
    ("twin temperature_c 300", lambda: RH56Twin(temperature_c=300),
     "temperature_c: 300 is out of range (allowed: 0..100 C)"),
    ("calibration pinch_full 1.5", lambda: RetargetCalibration(pinch_full=1.5),
     "pinch_full: 1.5 is out of range (allowed: 0..1)"),
    ("calibration open bend 720 deg", lambda: RetargetCalibration(open_bend_deg=(720, 0, 0, 0)),
     "open_bend_deg[0]: 720.0 is out of range (allowed: -180..180 deg)"),
    ("low-pass cutoff NaN", lambda: LowPass(math.nan), "cutoff_hz: nan is out of range"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "build", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_refused_naming_the_key_the_value_and_the_range(what, build, message):
    with pytest.raises(ConfigError) as ei:
        build()
    assert message in str(ei.value)
    assert "\n" not in str(ei.value)


def test_a_config_file_error_names_the_file_and_the_dotted_key(tmp_path):
    p = tmp_path / "hand.json"
    p.write_text(json.dumps({"haptics": {"saturation_g": 1e6}}))
    with pytest.raises(ConfigError, match=r"hand\.json: haptics\.saturation_g: 1000000\.0 is out of range"):
        load(HandPathConfig, p)
    p.write_text(json.dumps({"bus": {"idle_period_s": "fast"}}))
    with pytest.raises(ConfigError, match=r"hand\.json: bus\.idle_period_s: expected a number, got 'fast'"):
        load(HandPathConfig, p)


def test_a_saved_calibration_out_of_range_is_refused_naming_the_file_and_the_fix():
    cal = RetargetCalibration(glove_id="g1")
    path = save_calibration(cal)
    data = json.loads(path.read_text())
    data["pinch_start"] = -3
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"g1\.json: pinch_start: -3\.0 is out of range.*glovity glove calibrate"):
        load_calibration("g1")


def test_the_defaults_and_the_bundled_values_are_all_accepted():
    HandPathConfig()
    HandPathConfig(force_threshold_g=41, speed=1)
    HandBusConfig().validate()
    RH56Config(hand_id=254, baud=19200, ack_len=9, ack_success_byte=None)
    RH56Twin(hand_id=254, baud=57600, baud_register=1001)
