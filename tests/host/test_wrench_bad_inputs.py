"""Issue 9, wrench devices: every bad input is refused with one line naming the option or field, the value
and the allowed range (exit 2), before any device is opened. Domain checks first (the messages), then
the commands (the exit codes)."""

import json
import math

import pytest

from glovity.config import from_mapping
from glovity.errors import ConfigError

NAN = float("nan")


def cli(argv, capsys):
    from glovity.cli.main import main

    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse refuses some inputs itself (also exit 2)
        rc = exc.code
    return rc, capsys.readouterr().err


# -- domain checks: the message names the field, the value and the range ------------------------------


@pytest.mark.parametrize(
    "make, message",
    [
        # twins refuse bad constructor parameters
        (lambda: _forearm_twin(baud=5), "twin forearm: baud 5 has no XL330 Baud Rate code (valid: 9600, 57600"),
        (
            lambda: _forearm_twin(return_delay_time=300),
            "twin forearm: return_delay_time 300 is out of range (allowed: 0..254",
        ),
        (lambda: _forearm_twin(servo_ids=[1, 1, 2]), "twin forearm: servo_ids must be distinct ids 0..252"),
        (
            lambda: _forearm_twin(initial_position_deg=NAN),
            "twin forearm: initial_position_deg nan must be a finite angle",
        ),
        (lambda: _ft300_twin(serial="x"), "twin ft300: serial 'x' must look like ABC-1234"),
        (lambda: _ft300_twin(wrench=[NAN, 0, 0, 0, 0, 0]), "twin ft300: wrench[0] = nan must be a finite number"),
        (lambda: _ft300_twin(noise_force_n=-1.0), "twin ft300: noise_force_n -1.0 is out of range (allowed: 0..100 N)"),
        (lambda: _ft300_twin(slave_id=0), "twin ft300: slave_id 0 is out of range (allowed: 1..247)"),
        # safety settings have upper bounds: a typo cannot switch the safety off
        (
            lambda: _ft300_config(stale_after_s=1e9),
            "stale_after_s: 1000000000.0 is out of range (allowed: 0.015..0.5 s)",
        ),
        (lambda: _forearm_config(ramp_s=0.0), "ramp_s: 0.0 is out of range (allowed: 0.1..10 s)"),
        (
            lambda: _forearm_config(slew_deg_per_s=1e6),
            "slew_deg_per_s: 1000000.0 is out of range (allowed: 1..720 deg/s)",
        ),
        (lambda: _forearm_config(bus_watchdog_ms=0), "bus_watchdog_ms: 0 is out of range (allowed: 40..1000 ms)"),
        (lambda: _forearm_config(bus_watchdog_ms=110), "bus_watchdog_ms: 110 is not a multiple of 20 ms"),
        (
            lambda: _forearm_config(rx_timeout_floor_ms=250.0),
            "rx_timeout_floor_ms: 250 ms is more than half of bus_watchdog_ms",
        ),
        (lambda: _forearm_config(goal_current_ma=NAN), "goal_current_ma: must be a finite number, got nan"),
        (
            lambda: _path_config(stale_after_s=1e9),
            "stale_after_s: 1000000000.0 is out of range (allowed: 0.015..0.5 s)",
        ),
        (lambda: _path_config(stale_after_s=NAN), "stale_after_s: must be a finite number, got nan"),
        (lambda: _map({"c_max": 0.5}), "c_max: 0.5 is out of range (allowed: 1..10)"),
        (
            lambda: _map({"kappa_fx_deg_per_n": 1e9}),
            "kappa_fx_deg_per_n: 1000000000.0 is out of range (allowed: -50..50",
        ),
        (
            lambda: _map({"safe_min_deg": [0, 135, 135, 135], "safe_max_deg": [360, 225, 225, 225]}),
            "is 360 deg wide (allowed: at most 180 deg)",
        ),
        (lambda: _half_range(500.0), "--half-range-deg: 500 is out of range (allowed: 1..90 deg)"),
        (lambda: _half_range(NAN), "--half-range-deg: must be a finite number of degrees, got nan"),
        (lambda: _calibration(0.0, 360.0), "servo 1: range 0..360 deg is 360 deg wide (allowed: at most 180 deg)"),
        (lambda: _tare({"mass_kg": NAN}), "tare is not finite (bias, mass or centre of mass)"),
        (lambda: _tare({"bias": [1e6, 0, 0, 0, 0, 0]}), "is beyond the sensor's range (+-300 N, +-30 N*m)"),
        (
            lambda: _watchdog_for(5000.0),
            "rx_timeout_floor_ms: 5000 ms needs a Bus Watchdog of 10000 ms (allowed: up to 1000 ms)",
        ),
        (lambda: _run_options(duration_s=-1.0), "--duration-s: -1.0 is out of range"),
        (lambda: _run_options(orientation_rpy_deg=(NAN, 0.0, 0.0)), "--orientation-rpy-deg: needs three finite angles"),
    ],
)
def test_a_bad_value_is_refused_with_one_line_naming_it_its_value_and_the_range(make, message):
    with pytest.raises(ConfigError) as exc:
        make()
    text = str(exc.value)
    assert message in text and "\n" not in text


def _forearm_twin(**kw):
    from glovity.devices.forearm.twin import ForearmTwin

    return ForearmTwin(**kw)


def _ft300_twin(**kw):
    from glovity.devices.ft300.twin import FT300Twin

    return FT300Twin(**kw)


def _ft300_config(**kw):
    from glovity.devices.ft300.driver import FT300Config

    FT300Config(**kw).validate()


def _forearm_config(**kw):
    from glovity.devices.forearm.bus import ForearmConfig

    ForearmConfig(**kw).validate()


def _path_config(**kw):
    from glovity.paths.wrench_path import WrenchPathConfig

    WrenchPathConfig(**kw).validate()


def _map(data):
    from glovity.paths.wrench_map import WrenchMapConfig

    from_mapping(WrenchMapConfig, data)


def _half_range(v):
    from glovity.devices.forearm.calibration import check_half_range_deg

    check_half_range_deg(v)


def _calibration(lo, hi):
    from glovity.devices.forearm import calibration as calib

    from_mapping(
        calib.ForearmCalibration, {"device_id": "x", "servos": [{"servo_id": 1, "min_deg": lo, "max_deg": hi}]}
    )


def _tare(change):
    from glovity.paths.tare import TareResult

    d = {"bias": [0] * 6, "mass_kg": 0.5, "com_m": [0, 0, 0.05], **change}
    TareResult.from_dict(d)


def _watchdog_for(rx_ms):
    from glovity.devices.forearm.bus import min_watchdog_ms

    min_watchdog_ms(rx_ms)


def _run_options(**kw):
    from glovity.runtime.wrench_run import WrenchRunOptions

    WrenchRunOptions(**kw).validate()


def test_a_nan_wrench_from_a_callable_never_crashes_the_ft300_twin():
    """Regression (issue 9): `twin ft300 --wrench nan,...` crashed the twin's thread."""
    from glovity.devices.ft300 import FT300, FT300Config
    from glovity.devices.ft300.twin import FT300Twin

    values = {"w": [NAN, 0.0, 0.0, 0.0, 0.0, 0.0]}
    with FT300Twin(wrench_fn=lambda t: values["w"]) as twin:
        with FT300(FT300Config(port=twin.path)) as ft:  # Modbus reads of the wrench registers work too
            assert ft.wait_sample(0.3) is None  # no frame for a NaN: the host sees a stale stream
            values["w"] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            s = ft.wait_sample(2.0)
            assert s is not None and s.wrench[0] == pytest.approx(1.0)
        assert twin.invalid_wrenches > 0 and twin.error is None


# -- the commands: exit 2, one line, nothing opened ---------------------------------------------------------


@pytest.mark.parametrize(
    "argv, words",
    [
        (["twin", "forearm", "--baud", "5"], ["baud", "5"]),
        (["twin", "forearm", "--return-delay-time", "300"], ["return", "300"]),
        (["twin", "ft300", "--serial", "x"], ["serial", "x"]),
        (["twin", "ft300", "--wrench", "nan,0,0,0,0,0"], ["wrench", "nan"]),
        (["wrench", "run", "--twin", "--baud", "0"], ["baud", "0"]),
        (["wrench", "run", "--twin", "--duration-s", "-1"], ["duration", "-1"]),
        (["wrench", "run", "--twin", "--orientation-rpy-deg", "nan,0,0"], ["orientation", "nan"]),
    ],
)
def test_a_bad_argument_exits_2_with_one_line_naming_it(argv, words, capsys):
    rc, err = cli(argv, capsys)
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and "Traceback" not in err
    assert all(w in lines[-1].lower() for w in words), err


@pytest.mark.parametrize(
    "text, field",
    [
        ("[path]\nstale_after_s = 1e9\n", "path.stale_after_s: 1000000000.0 is out of range (allowed: 0.015..0.5 s)"),
        ("[forearm]\nramp_s = 0\n", "forearm.ramp_s: 0.0 is out of range (allowed: 0.1..10 s)"),
        ("c_max = 0.5\n", "c_max: 0.5 is out of range (allowed: 1..10)"),
        ("safe_max_deg = [359.0, 225.0, 225.0, 225.0]\n", "is 224 deg wide (allowed: at most 180 deg)"),
    ],
)
def test_a_bad_value_in_a_wrench_run_config_exits_2_naming_the_dotted_key(tmp_path, text, field, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text(text)
    rc, err = cli(["wrench", "run", "--twin", "--duration-s", "1", "--config", str(cfg)], capsys)
    assert rc == 2 and field in err and "Traceback" not in err


def test_an_implausible_tare_file_exits_2_naming_it(tmp_path, capsys):
    tare = tmp_path / "tare.json"
    tare.write_text(json.dumps({"bias": [0, 0, 0, 0, 0, 0], "mass_kg": math.inf, "com_m": [0, 0, 0]}))
    rc, err = cli(["wrench", "run", "--twin", "--duration-s", "1", "--tare-file", str(tare)], capsys)
    assert rc == 2 and "tare is not finite" in err


def test_calibrate_refuses_a_half_range_that_would_unlock_the_whole_turn_before_opening_the_port(capsys):
    """Regression (issue 9): --half-range-deg 500 gave the servos their whole turn."""
    rc, err = cli(
        ["wrench", "calibrate", "--port", "/dev/does-not-exist", "--non-interactive", "--half-range-deg", "500"],
        capsys,
    )
    assert rc == 2 and "--half-range-deg: 500 is out of range (allowed: 1..90 deg)" in err
    assert "does-not-exist" not in err  # refused before the port was touched
