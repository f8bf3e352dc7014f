"""Tare: least-squares bias, mass and COM, from synthetic data and from the FT twin over a pty."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from glovity import storage
from glovity.devices.ft300.driver import FT300, FT300Config
from glovity.devices.ft300.twin import FT300Twin
from glovity.paths.tare import (
    TareError,
    TareResult,
    compensate,
    fit_tare,
    gravity_in_sensor,
    payload_wrench,
    scripted_orientations,
)
from glovity.runtime.tare_capture import collect_readings

finite = dict(allow_nan=False, allow_infinity=False)


def synthetic(bias, mass, com, grav, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for g in grav:
        f = mass * g
        w = np.concatenate((f, np.cross(com, f))) + bias
        out.append(w + rng.normal(0, noise, 6))
    return np.array(out)


@given(
    st.tuples(*[st.floats(-20, 20, **finite)] * 6),
    st.floats(0.05, 3, **finite),
    st.tuples(*[st.floats(-0.2, 0.2, **finite)] * 3),
)
def test_fit_recovers_bias_mass_and_com_exactly_without_noise(bias, mass, com):
    grav = np.array([gravity_in_sensor(r) for r in scripted_orientations()])
    res = fit_tare(synthetic(np.array(bias), mass, np.array(com), grav), grav)
    assert res.bias == pytest.approx(bias, abs=1e-8)
    assert res.mass_kg == pytest.approx(mass, rel=1e-9)
    assert res.com_m == pytest.approx(com, abs=1e-8)
    assert res.residual_rms_force_n < 1e-9 and res.residual_rms_torque_nm < 1e-9


def test_unit_gravity_directions_are_scaled_by_standard_gravity():
    grav = np.array([gravity_in_sensor(r) for r in scripted_orientations()])
    data = synthetic(np.zeros(6), 0.5, np.array([0, 0, 0.1]), grav)
    unit = grav / np.linalg.norm(grav, axis=1, keepdims=True)
    assert fit_tare(data, unit).mass_kg == pytest.approx(0.5)


def test_coplanar_orientations_are_refused_with_a_fix():
    # rotating only about the sensor z axis while it points down: gravity never changes in the sensor
    grav = np.array([[0, 0, 9.81]] * 5)
    with pytest.raises(TareError, match="orientations"):
        fit_tare(synthetic(np.zeros(6), 1.0, np.zeros(3), grav), grav)
    with pytest.raises(TareError, match="3 or more"):
        fit_tare(np.zeros((2, 6)), np.ones((2, 3)))


def test_compensate_removes_bias_and_payload_at_a_new_orientation():
    tare = TareResult(np.array([1, -2, 3, 0.1, -0.2, 0.3]), 0.8, np.array([0.01, 0.0, 0.07]), 0, 0, 8)
    g = gravity_in_sensor(np.eye(3))  # sensor z up: gravity along -z
    contact = np.array([4.0, 0, 0, 0, 0.2, 0])
    raw = contact + tare.bias + payload_wrench(g, tare)
    assert compensate(raw, g, tare) == pytest.approx(contact)


def test_tare_result_roundtrips_through_the_calibration_store():
    tare = TareResult(np.arange(6.0), 0.6, np.array([0, 0, 0.08]), 0.05, 0.004, 8, sensor_serial="TWN-0001")
    path = storage.save_json(storage.calibration_path("ft300", "TWN-0001"), tare.to_dict())
    back = TareResult.from_dict(storage.load_json(path))
    assert back.bias == pytest.approx(tare.bias) and back.com_m == pytest.approx(tare.com_m)
    assert (back.mass_kg, back.n_samples, back.sensor_serial) == (0.6, 8, "TWN-0001")
    with pytest.raises(TareError, match="wrench tare"):
        TareResult.from_dict({"bias": [1, 2]})


def test_tare_from_noisy_twin_readings_through_the_driver():
    """The twin simulates a hand payload plus bias and noise; the fit recovers them and reports the residual."""
    bias = np.array([3.0, -1.5, 8.0, 0.12, -0.05, 0.02])
    mass, com = 0.62, np.array([0.005, -0.01, 0.085])
    twin = FT300Twin(
        bias=bias, payload_mass_kg=mass, payload_com_m=com, noise_force_n=0.15, noise_torque_nm=0.004, seed=7
    )
    with twin, FT300(FT300Config(port=twin.path)) as ft:
        wrenches, grav = collect_readings(
            ft,
            scripted_orientations(),
            lambda r: twin.set_gravity_in_sensor(gravity_in_sensor(r)),
            samples_per_pose=15,
            settle_s=0.05,
        )
    res = fit_tare(wrenches, grav)
    assert res.n_samples == len(scripted_orientations())
    assert res.mass_kg == pytest.approx(mass, abs=0.02)
    assert res.com_m == pytest.approx(com, abs=0.01)
    assert res.bias[:3] == pytest.approx(bias[:3], abs=0.1)
    assert res.bias[3:] == pytest.approx(bias[3:], abs=0.005)
    # residual: the mean of 15 samples of 0.15 N noise, plus 0.01 N encoding steps
    assert 0 < res.residual_rms_force_n < 0.15
    assert 0 < res.residual_rms_torque_nm < 0.004


def test_cli_wrench_tare_with_the_twin_saves_the_fit_per_serial(capsys):
    import json

    from glovity.cli.main import main

    rc = main(
        [
            "wrench",
            "tare",
            "--twin",
            "--samples",
            "5",
            "--settle-s",
            "0.03",
            "--sim-mass-kg",
            "0.5",
            "--sim-com-m",
            "0,0.01,0.1",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mass_kg"] == pytest.approx(0.5, abs=0.03)
    saved = TareResult.from_dict(storage.load_json(storage.calibration_path("ft300", "TWN-0001")))
    assert saved.mass_kg == pytest.approx(out["mass_kg"])
    assert saved.com_m == pytest.approx([0, 0.01, 0.1], abs=0.02)
    assert saved.meta["source"] == "twin" and len(saved.meta["orientations_rpy_deg"]) == 8


def test_cli_wrench_tare_reads_orientations_from_a_file_and_rejects_a_bad_one(tmp_path, capsys):
    from glovity.cli.main import main

    good = tmp_path / "poses.json"
    good.write_text('{"orientations_rpy_deg": [[180, 0, 0], [135, 0, 0], [180, 45, 0], [90, 0, 0]]}')
    assert (
        main(
            [
                "wrench",
                "tare",
                "--twin",
                "--orientations",
                str(good),
                "--samples",
                "3",
                "--settle-s",
                "0.02",
                "--no-save",
            ]
        )
        == 0
    )
    assert "4 orientations" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text('{"orientations_rpy_deg": [[180, 0]]}')
    assert main(["wrench", "tare", "--twin", "--orientations", str(bad)]) == 2  # bad input
    assert "orientations_rpy_deg" in capsys.readouterr().err
