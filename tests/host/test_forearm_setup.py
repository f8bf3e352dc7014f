"""First-time servo setup (setup.py, `glovity wrench setup-servo`) with the real dynamixel-sdk
against the forearm twin on a pty: the twin hears a client only at each servo's own baud (read
from the pty's termios), so a baud change that did not happen cannot pass."""

import json
import re

import dynamixel_sdk as sdk
import pytest
from hypothesis import given
from hypothesis import strategies as st

from glovity.cli.main import main
from glovity.devices.forearm import calibration as calib
from glovity.devices.forearm import setup as fs
from glovity.devices.forearm import xl330
from glovity.devices.forearm.bus import Forearm, ForearmConfig, open_port_handler
from glovity.devices.forearm.twin import ForearmTwin
from glovity.errors import ConfigError, DeviceError, DeviceNotFound

# Floor under the SDK's 34 ms reply timeout: the twin shares the GIL with the SDK's busy-polling
# reader, so on a loaded 2-core machine a reply can be late. Every silent id costs this long
# per baud, so the scans below ping a small id set.
PATIENT_MS = 100.0
ALL_BAUDS = fs.SCAN_BAUDS


@pytest.fixture
def make_twin():
    twins = []

    def _make(*args, **kw):
        tw = ForearmTwin(*args, **kw)
        tw.start()
        twins.append(tw)
        return tw

    yield _make
    for tw in twins:
        tw.stop()
        assert tw.error is None


def setup_on(twin, scan_ids=(1, 3), bauds=ALL_BAUDS):
    return fs.ServoSetup(twin.path, scan_ids=scan_ids, bauds=bauds, rx_timeout_floor_ms=PATIENT_MS)


def sdk_ping(path, baud, sid):
    """A ping with the real SDK from a client of its own, as any other tool would send it: (model, comm_result).
    With the same floor under the reply timeout as the setup: the SDK's own 34 ms missed a reply of the twin
    in this process under load (a flake: RX timeout where the servo was there)."""
    _, ph = open_port_handler(sdk, path, PATIENT_MS, "test ping")
    assert ph.setBaudRate(baud)
    try:
        model, res, _ = sdk.PacketHandler(2.0).ping(ph, sid)
    finally:
        ph.closePort()
    return model, res


def writes(twin):
    return twin.counts.get("write", 0) + twin.counts.get("sync write", 0)


# -- the twin's baud emulation, which the setup tests rely on ------------------------------


def test_twin_servo_answers_only_a_client_at_its_own_baud(make_twin):
    twin = make_twin(servo_ids=(1,), baud=57_600)
    assert sdk_ping(twin.path, 57_600, 1) == (xl330.MODEL_NUMBER, sdk.COMM_SUCCESS)
    assert twin.client_baud() == 57_600
    model, res = sdk_ping(twin.path, 1_000_000, 1)
    assert res == sdk.COMM_RX_TIMEOUT and twin.client_baud() == 1_000_000
    assert twin.baud_mismatch_bytes > 0


# -- the main path ------------------------------------------------------------------------


@pytest.mark.parametrize("status_id", ["new", "old"])
def test_factory_servo_found_at_57600_is_readdressed_to_id_3_at_1mbps(make_twin, status_id):
    twin = make_twin(servo_ids=(1,), baud=fs.FACTORY_BAUD)
    twin.id_write_status_id = status_id  # which id an ID write's status carries is UNCONFIRMED
    with setup_on(twin) as su:
        res = su.setup(3, 1_000_000)
    assert (res.found.servo_id, res.found.baud, res.found.model_number) == (1, 57_600, 1200)
    # torque off, then ID (to the old id), then Baud Rate (to the new id): the order matters
    assert res.written == [
        (1, xl330.ADDR_TORQUE_ENABLE, 0),
        (1, xl330.ADDR_ID, 3),
        (3, xl330.ADDR_BAUD_RATE, xl330.BAUD_TO_CODE[1_000_000]),
    ]
    assert res.verified is not None and (res.verified.servo_id, res.verified.baud) == (3, 1_000_000)
    assert sorted(twin.servos) == [3]
    assert twin.register(3, "id") == 3 and twin.register(3, "baud_rate") == 3
    # Seen by a separate client: gone at the factory address, present at the new one.
    assert sdk_ping(twin.path, 57_600, 1)[1] == sdk.COMM_RX_TIMEOUT
    assert sdk_ping(twin.path, 57_600, 3)[1] == sdk.COMM_RX_TIMEOUT
    assert sdk_ping(twin.path, 1_000_000, 3) == (1200, sdk.COMM_SUCCESS)


def test_four_servos_set_up_one_at_a_time_then_the_forearm_driver_connects(make_twin):
    twin = make_twin(servo_ids=(), baud=1_000_000)
    done = []
    for target in (3, 1, 4, 2):  # any order: each new servo is alone on the bus
        twin.add_servo()  # out of the box: id 1 at 57600
        with setup_on(twin, scan_ids=sorted({1, target})) as su:
            res = su.setup(target, 1_000_000)
        assert res.verified.servo_id == target
        done.append(twin.remove_servo(target))  # unplug it, label it, next one
    for servo in done:
        twin.plug_in(servo)
    assert twin.settings()["servo_ids"] == [1, 2, 3, 4]
    cfg = ForearmConfig(
        port=twin.path,
        baud=1_000_000,
        servo_ids=[1, 2, 3, 4],
        rx_timeout_floor_ms=250.0,
        bus_watchdog_ms=500,
        return_delay_time_us=0,
        neutral_settle_s=0.2,
    )
    with Forearm(cfg, calibration=calib.default_calibration([1, 2, 3, 4], "test")) as fa:
        st_ = fa.read_status()
        assert st_ is not None and len(st_.position_deg) == 4
        assert fa.torque_on
    assert all(twin.register(i, "return_delay_time") == 0 for i in (1, 2, 3, 4))


def test_servo_already_at_target_id_and_baud_is_verified_and_not_written(make_twin):
    twin = make_twin(servo_ids=(3,), baud=1_000_000)
    with setup_on(twin, bauds=(57_600, 1_000_000)) as su:
        res = su.setup(3, 1_000_000)
    assert res.written == [] and writes(twin) == 0
    assert "nothing to write" in res.steps[0]
    assert res.verified.servo_id == 3


def test_servo_at_another_baud_and_id_is_moved_to_2mbps(make_twin):
    twin = make_twin(servo_ids=(3,), baud=115_200)
    with setup_on(twin, scan_ids=(2, 3), bauds=(57_600, 115_200, 2_000_000)) as su:
        res = su.setup(2, 2_000_000)
    assert (res.found.servo_id, res.found.baud) == (3, 115_200)
    assert sorted(twin.servos) == [2] and twin.servo(2).baud == 2_000_000
    assert sdk_ping(twin.path, 2_000_000, 2)[1] == sdk.COMM_SUCCESS


# -- refusals -------------------------------------------------------------------------------


def test_two_servos_on_the_bus_are_refused_naming_both(make_twin):
    twin = make_twin(servo_ids=(1, 2), baud=57_600)
    with setup_on(twin, scan_ids=(1, 2)) as su:
        with pytest.raises(
            DeviceError, match="found servos 1 and 2 at 57600 bps: connect only the servo you want to set up"
        ) as exc:
            su.setup(3, 1_000_000)
    assert twin.path in str(exc.value)
    assert writes(twin) == 0 and sorted(twin.servos) == [1, 2]


def test_two_servos_at_different_bauds_are_refused_naming_each_with_its_baud(make_twin):
    twin = make_twin(servo_ids=(1,), baud=57_600)
    twin.add_servo(3, baud=1_000_000)
    with setup_on(twin, bauds=(57_600, 1_000_000)) as su:
        with pytest.raises(DeviceError, match="found servo 1 at 57600 bps and servo 3 at 1000000 bps"):
            su.setup(2, 1_000_000)
    assert writes(twin) == 0


def test_no_servo_is_an_error_naming_port_ids_bauds_and_fix(make_twin):
    twin = make_twin(servo_ids=(1,), baud=57_600)
    twin.set_responsive(1, False)  # unpowered
    with setup_on(twin) as su:
        with pytest.raises(DeviceNotFound) as exc:
            su.setup(3, 1_000_000)
    msg = str(exc.value)
    assert twin.path in msg and "ids 1, 3" in msg
    assert "9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000 bps" in msg
    assert "connect ONE servo" in msg and "without --scan-ids" in msg


def test_other_model_is_refused_and_not_written(make_twin):
    twin = make_twin(servo_ids=(), baud=57_600)
    twin.add_servo(1, model_number=1190)
    with setup_on(twin, bauds=(57_600, 1_000_000)) as su:
        with pytest.raises(
            DeviceError,
            match=r"servo 1 at 57600 bps is model 1190, not an XL330-M288 "
            r"\(model number 1200\)",
        ):
            su.setup(3, 1_000_000)
    assert writes(twin) == 0 and sorted(twin.servos) == [1]


def test_dry_run_plans_the_writes_and_writes_nothing(make_twin):
    twin = make_twin(servo_ids=(1,), baud=57_600)
    with setup_on(twin, bauds=(57_600, 1_000_000)) as su:
        res = su.setup(3, 1_000_000, dry_run=True)
    assert res.dry_run and res.written == [] and res.verified is None
    assert writes(twin) == 0
    assert sorted(twin.servos) == [1] and twin.servo(1).baud == 57_600
    plan = "\n".join(res.steps)
    assert "Torque Enable (64) = 0" in plan and "ID (7) = 3" in plan and "Baud Rate (8) = 3 (1000000 bps)" in plan
    assert plan.index("ID (7)") < plan.index("Baud Rate (8)")


@pytest.mark.parametrize("target_id,baud,field", [(253, 1_000_000, "id"), (3, 250_000, "baud"), (-1, 57_600, "id")])
def test_invalid_target_is_a_config_error_naming_the_field(target_id, baud, field):
    with pytest.raises(ConfigError, match=f"^{field}:"):
        fs.validate_target(target_id, baud)


def test_unopenable_port_names_it_and_the_fix(tmp_path):
    missing = str(tmp_path / "ttyUSB9")
    with pytest.raises(DeviceNotFound, match="cannot open .*ttyUSB9.*--port"):
        fs.ServoSetup(missing).connect()


# -- scan ---------------------------------------------------------------------------------


def test_broadcast_scan_lists_every_servo_with_id_model_firmware_and_baud(make_twin):
    twin = make_twin(servo_ids=(17,), baud=57_600)
    twin.add_servo(5, baud=1_000_000)
    with fs.ServoSetup(twin.path, bauds=(57_600, 1_000_000)) as su:  # broadcast: finds any id
        scan = su.scan()
    got = [(s.servo_id, s.model_number, s.firmware_version, s.baud) for s in scan.servos]
    assert got == [(17, 1200, xl330.FIRMWARE_VERSION, 57_600), (5, 1200, xl330.FIRMWARE_VERSION, 1_000_000)]
    assert scan.scan_ids is None and writes(twin) == 0


@given(
    st.lists(
        st.tuples(st.integers(0, 252), st.sampled_from(ALL_BAUDS)), min_size=1, max_size=6, unique_by=lambda p: p[0]
    )
)
def test_refusal_text_names_every_servo_with_its_own_baud(pairs):
    text = fs.describe_servos([fs.FoundServo(i, 1200, 52, b) for i, b in pairs])
    parsed = {
        int(baud): sorted(int(i) for i in re.findall(r"\d+", ids))
        for ids, baud in re.findall(r"servos? ((?:\d+(?:, | and )?)+) at (\d+) bps", text)
    }
    expected = {}
    for i, b in pairs:
        expected.setdefault(b, []).append(i)
    assert parsed == {b: sorted(ids) for b, ids in expected.items()}


# -- CLI ------------------------------------------------------------------------------------


def test_cli_setup_servo_readdresses_and_scan_lists_the_result(make_twin, capsys):
    twin = make_twin(servo_ids=(1,), baud=57_600)
    assert (
        main(
            [
                "wrench",
                "setup-servo",
                "--id",
                "2",
                "--port",
                twin.path,
                "--scan-ids",
                "1-2",
                "--scan-bauds",
                "57600,1000000",
                "--rx-timeout-ms",
                str(PATIENT_MS),
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["found"]["id"] == 1 and out["verified"] == {**out["verified"], "id": 2, "baud": 1_000_000}
    assert (
        main(
            [
                "wrench",
                "setup-servo",
                "--scan",
                "--port",
                twin.path,
                "--scan-ids",
                "1-2",
                "--scan-bauds",
                "57600,1000000",
                "--rx-timeout-ms",
                str(PATIENT_MS),
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "XL330-M288" in table and "1000000 (3)" in table


def test_cli_setup_servo_without_id_or_scan_is_refused(capsys):
    assert main(["wrench", "setup-servo", "--port", "/dev/null"]) == 2  # bad input
    assert "--id" in capsys.readouterr().err


def test_cli_setup_servo_help_explains_one_servo_at_a_time(capsys):
    with pytest.raises(SystemExit):
        main(["wrench", "setup-servo", "--help"])
    text = capsys.readouterr().out
    assert "ONE SERVO AT A TIME" in text and "--dry-run" in text and "--scan" in text
