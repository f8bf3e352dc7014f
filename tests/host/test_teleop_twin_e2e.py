"""End to end on the world twin through the real host stack: `glovity twin world --operator page-flip`
(the scripted operator in the twin process) against the rig's drivers and paths in this process
(tests/host/teleop_harness.py: GloveLink -> hand path -> RH56; FT300 -> wrench path -> forearm;
RemoteTracker -> arm path -> URDriver)."""

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from teleop_harness import HostHarness, WorldTwinProcess  # noqa: E402

from glovity.world.channels import ControlClient, WorldStateClient  # noqa: E402

PAGE_FLIP_SEED = 2  # the album's raised half 1.3 cm; the bench covers 0..5 cm


@pytest.mark.slow
def test_scripted_page_flip_through_the_host_stack_presses_feels_and_flips():
    tw = WorldTwinProcess(["--task", "page-flip", "--operator", "page-flip", "--seed", str(PAGE_FLIP_SEED)])
    samples = []
    stop = threading.Event()
    try:
        with HostHarness(tw.info) as h:
            world = WorldStateClient(tw.info["channels"]["world"]).connect()

            def watch() -> None:
                # what the world and the host saw, side by side, at ~25 Hz
                while not stop.is_set():
                    st = world.get()
                    ws = h.wrench_path.stats()
                    g = h.glove.latest()
                    samples.append(
                        {
                            "index_pad_n": st["pad_forces_n"]["index"],
                            "ft_truth": np.array(st["ft300_wrench"]),
                            "servo_cmd": None if ws["command_deg"] is None else np.array(ws["command_deg"]),
                            "erm_index": None if g is None else g.erm_duty[1],
                            "phase": st["operator"]["phase"],
                            "wrench_safe": ws["safe"],  # servos at neutral (a stale FT stream on a loaded machine)
                        }
                    )
                    stop.wait(0.04)

            th = threading.Thread(target=watch, daemon=True)
            th.start()
            result = tw.wait_operator(90.0)
            stop.set()
            th.join(2.0)
            world.close()
            glove_rate = h.glove.stats["rate_hz"]
            hand = h.hand_path.status()
            arm_errors = list(h.arm_errors)
    finally:
        stopped = tw.stop()
    assert result is not None, f"no operator result; twin stderr: {tw.stderr[-2000:]}"
    assert not arm_errors
    assert result["success"], f"page flip failed: {result}"
    assert result["contact_felt"] and result["feedback"] is True

    # Pressing the page: a wrench that moves the forearm servos the way the mapping predicts (the
    # world's own FT300 reading, minus its free-air value, through the same Eq. 1-2 mapper).
    from glovity.paths.wrench_map import WrenchMapper, load_map_config

    mapper = WrenchMapper(load_map_config())
    free = [s for s in samples if s["phase"] == "reach" and s["servo_cmd"] is not None]
    pressed = [
        s
        for s in samples
        if s["phase"] in ("press", "slide")
        and s["index_pad_n"] > 5.0
        and s["servo_cmd"] is not None
        and not s["wrench_safe"]
    ]
    assert free and len(pressed) >= 3, (len(free), len(pressed))
    ft0 = np.mean([s["ft_truth"] for s in free], axis=0)
    cmd0 = np.mean([s["servo_cmd"] for s in free], axis=0)
    cos, moved_deg = [], []
    for s in pressed:
        predicted = mapper.map(s["ft_truth"] - ft0) - mapper.neutral_deg
        moved = s["servo_cmd"] - cmd0
        moved_deg.append(float(np.linalg.norm(moved)))
        cos.append(float(predicted @ moved / (np.linalg.norm(predicted) * np.linalg.norm(moved) + 1e-9)))
    # the samples lag each other (the world's truth now, the command after the FT300 stream, the filter
    # and the sync write): compare medians over the press and slide, not single samples
    assert np.median(moved_deg) > 2.0, moved_deg  # the arm is pressed on, noticeably
    assert np.median(cos) > 0.8, cos
    # Contact drives the ERMs: the glove applied an index duty while the pad pressed the page.
    assert max(s["erm_index"] or 0.0 for s in pressed) > 0.1
    # The hand path followed the glove's pose (fist, index almost straight) at about the glove's rate
    # (100 Hz; the 97 Hz target over whole trials is bench_operator.py's: a loaded CI machine starves some).
    assert glove_rate >= 90.0
    assert hand["angles"][0] < 300 and hand["angles"][3] > 600, hand["angles"]
    # The twin process kept (about) real time with everything hosted and the host running. The target,
    # 0.98, is checked by tests/bench/bench_operator.py; here a gross regression on a machine that other
    # jobs load (a late reset drops up to the physics' max_lag_s of simulated time).
    assert stopped is not None and stopped["physics"]["real_time_factor"] >= 0.95, stopped


def test_the_pinch_closes_the_hand_through_the_glove_firmware_and_the_hand_path():
    tw = WorldTwinProcess(["--task", "pinch", "--devices", "glove,rh56", "--arm-start", "home"])
    try:
        with HostHarness(tw.info, wrench=False, arm=False) as h, ControlClient(tw.info["channels"]["control"]) as c:

            def thumb_index():
                a = h.hand_path.status()["angles"]
                return None if a is None else (a[3], a[4])

            deadline = time.monotonic() + 10.0
            while (ti := thumb_index()) is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert ti is not None and ti[0] > 800, ti  # open hand at rest
            assert c.request({"person": "pinch", "closure": 1.0})["ok"]
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                ti = thumb_index()
                if ti[0] < 600 and ti[1] < 600:
                    break
                time.sleep(0.05)
            assert ti[0] < 600 and ti[1] < 600, ti  # index and thumb closed toward the pinch pose
            assert h.glove.latest().pinch > 0.8
            # the same control requests work as JSON lines on the twin's stdin (answered on its stdout)
            tw.control({"query": "devices"})
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not any("devices" in e for e in tw.events):
                time.sleep(0.05)
            reply = next(e for e in tw.events if "devices" in e)
            assert reply["devices"]["glove"]["hosted"] and not reply["devices"]["forearm"]["hosted"]
    finally:
        tw.stop()
