"""End to end on the world twin through the teleop runtime (configs/sim.toml, the operator started by hand):
the person's pinch closes the RH56 through the glove firmware and the hand path; then the scripted
operator reaches and presses the page: the wrench it produces moves the forearm servos in the direction
the mapping predicts (checked against the world's own FT300 reading) and the contact drives the glove's
ERMs. One lean run; the seeded success-rate trials of the page flip are in tests/bench/bench_operator.py."""

import dataclasses
import threading
import time

import numpy as np
import pytest

from glovity.paths.wrench_map import WrenchMapper, load_map_config
from glovity.runtime.rig_config import default_config_path, load_rig_config
from glovity.runtime.runtime import Runtime
from glovity.world.channels import ControlClient, WorldStateClient


PRESSING = ("descend", "press", "slide")  # the operator's phases with the fingertip on the page


def wait_for(pred, timeout_s: float, period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


@pytest.mark.slow
def test_pinch_closes_the_hand_then_pressing_the_page_moves_the_servos_as_mapped_and_drives_the_erms():
    cfg = load_rig_config(default_config_path())
    cfg.twin = dataclasses.replace(cfg.twin, operator_start="manual")
    samples = []
    stop = threading.Event()
    with Runtime(cfg) as rt:
        info = rt.twin_info
        with ControlClient(info["channels"]["control"]) as ctl, WorldStateClient(info["channels"]["world"]) as world:

            def thumb_index():
                a = rt.status()["hand"]["angles"]
                return None if a is None else (a[3], a[4])

            assert wait_for(lambda: (ti := thumb_index()) is not None and ti[0] > 800, 10.0)  # open at rest
            assert ctl.request({"person": "pinch", "closure": 1.0})["ok"]
            assert wait_for(lambda: max(thumb_index()) < 600, 10.0), thumb_index()  # the pinch closes the hand
            assert rt.status()["glove"]["pinch"] > 0.8
            assert ctl.request({"person": "pinch", "closure": 0.0})["ok"]
            assert wait_for(lambda: thumb_index()[0] > 800, 10.0), thumb_index()  # the index opens again

            def watch() -> None:  # the world's truth and the host's commands side by side
                while not stop.is_set():
                    w = world.get()
                    st = rt.status()
                    cmd = st["servos"]["command_deg"]
                    samples.append(
                        {
                            "phase": w["operator"]["phase"],
                            "index_pad_n": w["pad_forces_n"]["index"],
                            "ft_truth": np.array(w["ft300_wrench"]),
                            "servo_cmd": None if cmd is None or st["paths"]["wrench"]["safe"] else np.array(cmd),
                            "erm_index": st["glove"]["erm_applied"][1],
                        }
                    )
                    stop.wait(0.04)

            th = threading.Thread(target=watch, daemon=True)
            th.start()
            assert ctl.operator("start")["ok"]

            def pressed():
                return [s for s in samples if s["phase"] in PRESSING and s["index_pad_n"] > 3.0]

            def enough() -> bool:
                # what the checks below compare: free-air and pressed samples while the wrench path commands
                # (a loaded machine puts it in its safe state now and then: wait for those too, besides 20
                # pressed samples of any kind, a press well under way)
                free = [s for s in samples if s["phase"] == "reach" and s["servo_cmd"] is not None]
                usable = [s for s in pressed() if s["servo_cmd"] is not None]
                return len(free) >= 3 and len(pressed()) >= 20 and len(usable) >= 10

            try:
                assert wait_for(enough, 60.0), [(s["phase"], round(s["index_pad_n"], 1)) for s in samples]
            finally:
                stop.set()
                th.join(2.0)
        status = rt.status()
    report = rt.report
    assert report.left_safe, report.problems
    free = [s for s in samples if s["phase"] == "reach" and s["servo_cmd"] is not None]
    press = [s for s in pressed() if s["servo_cmd"] is not None]
    assert len(free) >= 3 and len(press) >= 10, (len(free), len(press))
    # The mapping on the world's own reading (minus its free-air value) predicts where the servos go.
    mapper = WrenchMapper(load_map_config())
    ft0 = np.median([s["ft_truth"] for s in free], axis=0)
    cmd0 = np.median([s["servo_cmd"] for s in free], axis=0)
    predicted = np.median([mapper.map(s["ft_truth"] - ft0) - mapper.neutral_deg for s in press], axis=0)
    moved = np.median([s["servo_cmd"] - cmd0 for s in press], axis=0)
    assert np.linalg.norm(moved) > 2.0, moved  # the arm is pressed on, noticeably
    cos = float(predicted @ moved / (np.linalg.norm(predicted) * np.linalg.norm(moved)))
    assert cos > 0.8, (predicted, moved)
    # Contact drives the ERMs: the glove applied an index duty while the pad pressed the page.
    assert max(s["erm_index"] for s in press) > 0.1
    # Every path ran, and the arm followed the operator (engaged by its clutch).
    assert all(status["paths"][p]["outputs"] > 0 for p in ("hand", "haptics", "wrench", "arm"))
