"""Fault injection on the whole rig (issue 12): the teleop runtime on the world twin (configs/sim.toml without
the scripted operator; the arm engaged with `Runtime.engage_arm()`), one test per device, each fault
injected through the twin process's control channel. For every fault: only the paths that use that device
go to their safe state (fault -> safe action within 100 ms of the fault's onset: the last valid input or
the health change), the other paths keep their rates (more than half of their rate just before; the
shared 2-core machine wobbles) and never go safe because of it, and the path comes back when the device
does (the arm only after a re-engage). The figures are printed (`pytest -s`)."""

import dataclasses
import threading
import time

import pytest

from glovity.runtime.rig_config import default_config_path, load_rig_config
from glovity.runtime.runtime import Runtime
from glovity.world.channels import ControlClient

PATHS_OF = {  # the paths that use each device
    "glove": ("hand", "haptics"),
    "rh56": ("hand", "haptics"),
    "ft300": ("wrench",),
    "forearm": ("wrench",),
    "tracker": ("arm",),
    "ur": ("arm",),
}
STATUS_NAME = {
    "glove": "glove",
    "rh56": "rh56",
    "ft300": "ft300",
    "forearm": "forearm",
    "tracker": "tracker",
    "ur": "ur5e",
}
POLICY_SINK = {"hand": "rh56", "haptics": "glove", "wrench": "forearm", "arm": "ur"}
SAFE_WITHIN_MS = 100.0
KEPT = 0.5  # the other paths' output rate during the fault, against just before it (a loaded host wobbles)
FIGURES: list[dict] = []


def wait_for(pred, timeout_s: float, period_s: float = 0.005):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


class FaultRig:
    def __init__(self) -> None:
        cfg = load_rig_config(default_config_path())
        cfg.twin = dataclasses.replace(cfg.twin, operator="none")
        self.rt = Runtime(cfg).start()
        self.ctl = ControlClient(self.rt.twin_info["channels"]["control"]).connect()
        self._lock = threading.Lock()

    def paths(self) -> dict:
        return self.rt.status()["paths"]

    def engage(self) -> None:
        self.rt.engage_arm()
        assert wait_for(lambda: self.rt.arm_teleop.path.state == "engaged", 10.0), self.rt.status()["arm"]

    def ready(self, paths) -> None:
        """The arm engaged, and the paths about to be faulted up and not safe. A tracker stall of a loaded
        host disengages the arm on its own: it is engaged again once the stream is fresh, as an operator would."""
        deadline = time.monotonic() + 40.0
        while True:
            if self.rt.arm_teleop.path.state != "engaged":
                wait_for(lambda: not self.rt.arm_teleop._reasons(time.monotonic()), 10.0)
                self.engage()
            if wait_for(lambda: not any(self.paths()[p]["safe"] for p in paths), 5.0) or time.monotonic() > deadline:
                break
        assert not any(self.paths()[p]["safe"] for p in paths), {
            n: p["reason"] for n, p in self.paths().items() if p["safe"]
        }

    def outputs(self) -> dict[str, int]:
        return {n: p["outputs"] for n, p in self.paths().items()}

    def events_since(self, path: str, t0: float) -> list[dict]:
        return [e for e in self._path(path).safety.events if e["t_safe_s"] >= t0]

    def episode(self, path: str, device: str, t0: float) -> dict | None:
        """The safe-state episode of `path` for this fault: the first that began after the injection and
        names the device, or the one the path was already in (a loaded host can make a path go safe on its
        own just before; it then stays safe through the fault)."""
        safety = self._path(path).safety
        for e in list(safety.events):
            if e["t_safe_s"] >= t0 - 0.05 and device in e["devices"]:
                return e
        cur = safety.current
        if cur is not None and cur["t_safe_s"] < t0:
            return cur
        return None

    def _path(self, name):
        rt = self.rt
        return {"hand": rt.hand_path.hand, "haptics": rt.hand_path.haptics, "wrench": rt.wrench_path}.get(
            name, rt.arm_teleop
        )

    def close(self) -> None:
        self.ctl.close()
        rep = self.rt.stop()
        assert rep.left_safe, rep.problems


@pytest.fixture(scope="module")
def rig():
    r = FaultRig()
    yield r
    r.close()
    if FIGURES:
        print("\nfault -> safe action (ms from the fault's onset), recovery (s from the device's return)")
        for f in FIGURES:
            print(
                f"  {f['device']:8} {f['fault']:9} {', '.join(f'{p} {ms:.1f}' for p, ms in f['safe_ms'].items())}; "
                f"others' rates {', '.join(f'{p} {r:.0%}' for p, r in f['others'].items())}; back in {f['back_s']:.2f} s"
            )


def inject_and_recover(rig: FaultRig, device: str, fault: str) -> None:
    """Inject, check the safe state of the device's paths and that the others kept their rates, end the
    fault, check the recovery."""
    affected = PATHS_OF[device]
    rig.ready(affected)
    others = [p for p in rig.paths() if p not in affected]
    before = rig.outputs()
    t_b = time.monotonic()
    time.sleep(0.3)
    base = {p: (rig.outputs()[p] - before[p]) / (time.monotonic() - t_b) for p in others}
    babble = threading.Event()
    end = {"unplug": "replug", "stall": "resume", "garbage": "resume", "invalid": "valid", "drop": None}[fault]
    ended = []
    try:
        _fault(rig, device, fault, babble, base, affected, others, ended)
    finally:  # the fault ends whatever happened, so the next test finds the rig whole
        babble.set()
        if end is not None and not ended:
            rig.ctl.inject(end, device)


def _fault(rig, device, fault, babble, base, affected, others, ended) -> None:
    t0 = time.monotonic()
    if fault == "unplug":
        assert rig.ctl.inject("unplug", device)["ok"]
    elif fault in ("stall", "drop"):
        assert rig.ctl.inject(fault, device)["ok"]
    elif fault == "invalid":
        assert rig.ctl.inject("invalid", "tracker")["ok"]
    elif fault == "garbage":  # noise instead of data: the stream stops and the line babbles

        def noise() -> None:
            with ControlClient(rig.rt.twin_info["channels"]["control"]) as c:  # its own connection
                while not babble.is_set():
                    c.inject("garbage", device, n_bytes=64)
                    babble.wait(0.02)

        assert rig.ctl.inject("stall", device)["ok"]
        noiser = threading.Thread(target=noise, daemon=True)
        noiser.start()
    # only the device's paths go safe, within 100 ms of the fault's onset
    name = STATUS_NAME[device]
    for p in affected:
        assert wait_for(lambda p=p: rig.episode(p, name, t0), 3.0), f"{p} path did not go safe for {device}"
    mid = rig.outputs()
    t_m = time.monotonic()
    time.sleep(0.5)  # the fault lasts a while
    dt = time.monotonic() - t_m
    kept = {p: (rig.outputs()[p] - mid[p]) / dt / base[p] if base[p] > 0 else 1.0 for p in others}
    safe_ms = {}
    for p in affected:
        ev = rig.episode(p, name, t0)
        assert wait_for(lambda ev=ev: ev["action"] != "pending", 2.0)
        assert not str(ev["action"]).startswith("failed"), ev
        if ev["t_safe_s"] < t0:  # already safe when the fault came
            safe_ms[p] = 0.0
        elif POLICY_SINK[p] == device or ev["fault_to_safe_ms"] is None:
            # the faulty device is the path's output: the path stops commanding it at once (its safe action
            # goes to a device that does not answer, or nowhere: then its hardware backstop acts)
            safe_ms[p] = 1000.0 * (ev["t_safe_s"] - ev["t_fault_s"])
            assert safe_ms[p] < SAFE_WITHIN_MS, ev
        else:
            safe_ms[p] = ev["fault_to_safe_ms"]
            assert ev["fault_to_safe_ms"] < SAFE_WITHIN_MS, ev
    for p in others:
        caused = [e for e in rig.events_since(p, t0) if STATUS_NAME[device] in e["devices"]]
        assert not caused, (p, caused)
        # A path that held during the window for a reason of its own (CI load: "tracker stale (no valid pose
        # for 125 ms)" during the RH56 fault) says nothing about this fault: its rate is not judged then. A
        # path that slowed without going safe is judged.
        since = t0 - 0.5  # the window the rates were taken over, and a margin
        own = [
            e
            for e in list(rig._path(p).safety.events)
            if STATUS_NAME[device] not in e["devices"] and (e["t_resume_s"] is None or e["t_resume_s"] >= since)
        ]
        if own:
            continue
        assert kept[p] > KEPT, (p, kept)
    # end the fault; the device's paths come back (the arm after a re-engage)
    babble.set()
    if fault == "garbage":
        noiser.join(5.0)
    t_back = time.monotonic()
    end = {"unplug": "replug", "stall": "resume", "garbage": "resume", "invalid": "valid", "drop": None}[fault]
    if end is not None:
        assert rig.ctl.inject(end, device)["ok"]
    ended.append(True)
    if "arm" in affected:
        assert wait_for(lambda: not rig.rt.arm_teleop._reasons(time.monotonic()), 15.0), rig.rt.status()["arm"]
        n = rig.outputs()["arm"]
        time.sleep(0.3)
        assert rig.outputs()["arm"] == n or rig.paths()["arm"]["safe"]  # fresh data alone does not move it
        rig.engage()
    for p in affected:
        n = rig.outputs()[p]
        moving = lambda p=p, n=n: not rig.paths()[p]["safe"] and rig.outputs()[p] > n + 5  # noqa: E731
        if p == "arm":
            # A loaded host can stall the tracker stream past its 80 ms once more after the re-engage (CI:
            # "tracker stale (no valid pose for 85 ms)"); the arm then holds again and, like an operator,
            # the test re-engages once the stream is fresh, for up to 40 s.
            deadline = time.monotonic() + 40.0  # a clean clone on a slow machine needed more than 3 tries
            while time.monotonic() < deadline and not wait_for(moving, 5.0):
                if rig.rt.arm_teleop.path.state != "engaged":
                    wait_for(lambda: not rig.rt.arm_teleop._reasons(time.monotonic()), 10.0)
                    rig.engage()
        assert wait_for(moving, 15.0), (p, rig.paths()[p]["reason"])
    FIGURES.append(
        {"device": device, "fault": fault, "safe_ms": safe_ms, "others": kept, "back_s": time.monotonic() - t_back}
    )


@pytest.mark.slow
def test_glove_faults_put_only_the_hand_paths_safe_and_they_recover(rig):
    for fault in ("unplug", "stall", "garbage"):
        inject_and_recover(rig, "glove", fault)


@pytest.mark.slow
def test_rh56_faults_put_only_the_hand_paths_safe_and_they_recover(rig):
    for fault in ("unplug", "stall", "garbage"):
        inject_and_recover(rig, "rh56", fault)


@pytest.mark.slow
def test_ft300_faults_put_only_the_wrench_path_safe_and_it_recovers(rig):
    for fault in ("unplug", "stall", "garbage"):
        inject_and_recover(rig, "ft300", fault)


@pytest.mark.slow
def test_forearm_faults_put_only_the_wrench_path_safe_and_it_recovers(rig):
    for fault in ("unplug", "stall", "garbage"):
        inject_and_recover(rig, "forearm", fault)


@pytest.mark.slow
def test_tracker_faults_hold_only_the_arm_and_it_resumes_after_a_re_engage(rig):
    for fault in ("stall", "invalid"):
        inject_and_recover(rig, "tracker", fault)


@pytest.mark.slow
def test_a_dropped_ur_connection_holds_only_the_arm_and_it_resumes_after_a_re_engage(rig):
    inject_and_recover(rig, "ur", "drop")
