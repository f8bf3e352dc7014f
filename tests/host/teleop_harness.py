"""A small host side for the world twin, wired from the existing pieces, for the operator's end-to-end
tests and tests/bench/bench_operator.py (until the teleop runtime, runtime/ on main, replaces it).

Twin process: `glovity twin world --operator TASK` (world, UR, FT300, RH56, glove, forearm, the
scripted operator, the channels). Host (this process), exactly the rig's drivers and paths:
  GloveLink -> runtime.hand.HandPath (retarget -> RH56 driver; RH56 forces -> glove ERMs)
  FT300 -> paths.wrench_path.WrenchPath (bias tare -> filter -> Eq. 1-2 -> Forearm)
  RemoteTracker (the tracker channel) -> paths.arm.ArmPath (clutch, alignment, limits) -> URDriver,
  with the compensated FT300 wrench on the arm path's and the driver's force stop.
The bias tare is the FT300's mean reading at rest before the run (the hand's weight included): valid
while the hand keeps its orientation, as the scripted operator does (it only translates its wrist).
"""

from __future__ import annotations

import threading
import time
from contextlib import ExitStack

from glovity.world.process import WorldTwinProcess  # noqa: F401 - re-exported for the tests and the bench

import numpy as np

PATIENT_STALE_S = 0.15  # the FT stream's stale bound here (the drivers' default: 0.05 s; see _start_ft)


class HostHarness:
    """The host side on a WorldTwinProcess's ports and channels (see the module docstring)."""

    def __init__(self, info: dict, hand: bool = True, wrench: bool = True, arm: bool = True) -> None:
        self.info = info
        self.want = {"hand": hand, "wrench": wrench, "arm": arm}
        self._stack = ExitStack()
        self.glove = self.hand_path = self.ft = self.forearm = self.wrench_path = None
        self.arm = self.arm_path = self.tracker = None
        self.tare = None
        self.arm_events: list[tuple[float, str]] = []
        self.arm_steps = 0
        self.arm_errors: list[str] = []
        self._want_engage = False
        self._clutch = False
        self._lock = threading.Lock()

    # -- start -------------------------------------------------------------------------------
    def start(self) -> HostHarness:
        try:
            if self.want["wrench"] or self.want["arm"]:
                self._start_ft()
            if self.want["hand"]:
                self._start_hand()
            if self.want["wrench"]:
                self._start_wrench()
            if self.want["arm"]:
                self._start_arm()
        except BaseException:
            self.stop()
            raise
        return self

    def _start_ft(self) -> None:
        from glovity.devices.ft300 import FT300, FT300Config
        from glovity.paths.tare import TareResult

        # Patient stream bounds: these end-to-end tests pin the feedback loop (press -> feel -> flip); the 100 ms
        # fault -> safe bounds are pinned by test_teleop_faults and test_wrench_faults. With the drivers' 50 ms
        # a loaded host put the servos at neutral dozens of times mid-press, and the operator, feeling nothing,
        # pressed into the force stop (make test on a clean clone: "excessive force stop").
        self.ft = self._stack.enter_context(
            FT300(FT300Config(port=self.info["ft300"]["port"], stale_after_s=PATIENT_STALE_S))
        )
        got = []
        deadline = time.monotonic() + 10.0
        while len(got) < 50 and time.monotonic() < deadline:
            s = self.ft.wait_sample(1.0)
            if s is not None:
                got.append(s.wrench)
        if len(got) < 50:
            raise RuntimeError("FT300 twin: fewer than 50 frames in 10 s for the bias tare")
        self.tare = TareResult(np.mean(got, axis=0), 0.0, np.zeros(3), 0.0, 0.0, len(got), sensor_serial="twin")
        self.ft.add_listener(self._on_ft)

    def _start_hand(self) -> None:
        from glovity.devices.glove.link import GloveLink, GloveLinkConfig
        from glovity.devices.rh56.bus import HandBus
        from glovity.devices.rh56.driver import RH56, RH56Config
        from glovity.paths.hand_path import HandPathConfig
        from glovity.runtime.hand import HandPath
        from glovity.paths.retarget import RetargetCalibration, Retargeter, load_profile

        s = self._stack
        self.glove = GloveLink(GloveLinkConfig(port=self.info["glove"]["port"]))
        s.callback(self.glove.close)
        self.glove.connect()
        hand = RH56(RH56Config(port=self.info["rh56"]["port"]))
        s.callback(hand.close)
        hand.connect()
        pcfg = HandPathConfig()
        cal = RetargetCalibration(glove_id=self.glove.glove_id)
        self.hand_path = HandPath(
            self.glove, HandBus(hand, pcfg.bus), Retargeter(load_profile(pcfg.profile), cal, pcfg.cutoff_hz), pcfg
        )
        s.enter_context(self.hand_path)

    def _start_wrench(self) -> None:
        from glovity.devices.forearm.bus import Forearm, ForearmConfig, min_watchdog_ms
        from glovity.paths.wrench_filter import DynamicWindowFilter
        from glovity.paths.wrench_map import WrenchMapper, combined_limits, load_map_config
        from glovity.paths.wrench_path import WrenchPathConfig
        from glovity.runtime.wrench import WrenchPath

        s = self._stack
        self.forearm = s.enter_context(
            Forearm(
                ForearmConfig(
                    port=self.info["forearm"]["port"],
                    device_id="twin",
                    rx_timeout_floor_ms=250.0,
                    bus_watchdog_ms=min_watchdog_ms(250.0),
                )
            )
        )
        map_cfg = load_map_config()
        neutral, lo, hi = combined_limits(map_cfg, self.forearm)
        self.mapper = WrenchMapper(map_cfg.with_servo_limits(neutral, lo, hi))
        self.wrench_path = WrenchPath(
            self.ft,
            self.forearm,
            self.mapper,
            DynamicWindowFilter(map_cfg.filter),
            self.tare,
            config=WrenchPathConfig(stale_after_s=PATIENT_STALE_S),
        )
        s.enter_context(self.wrench_path)

    def _start_arm(self) -> None:
        from glovity.devices.arm.driver import URDriver, URDriverConfig
        from glovity.devices.tracker.remote import RemoteTracker, RemoteTrackerConfig
        from glovity.paths.arm import ArmPath, ArmPathConfig, FrameAlignment
        from glovity.paths.arm_limits import ForceLimit
        from glovity.world.lockstep import twin_arm_limits

        s = self._stack
        al = self.info["tracker"]["alignment"]
        alignment = FrameAlignment(np.array(al["rotation"]), np.array(al["translation_m"]), 0.0, "world twin")
        limits = twin_arm_limits()
        self.arm = URDriver(URDriverConfig(host=self.info["address"]), force_guard=ForceLimit(limits))
        s.callback(self.arm.close)
        self.arm.connect()
        st = self.arm.wait_for(lambda st: st.q_rad is not None and st.ok, 20.0)
        if st is None:
            raise RuntimeError(f"UR twin not ready: {self.arm.status()}")
        self.arm_path = ArmPath(ArmPathConfig(limits=limits), alignment)
        self.tracker = RemoteTracker(RemoteTrackerConfig(path=self.info["channels"]["tracker"]))
        s.callback(self.tracker.close)
        self.tracker.add_listener(self._on_pose)
        self.tracker.connect()

    # -- the event-driven arm and force paths -------------------------------------------------
    def _on_ft(self, sample) -> None:
        from glovity.paths.tare import compensate

        if self.arm_path is None:
            return
        w = compensate(sample.wrench, (0.0, 0.0, -9.80665), self.tare)
        with self._lock:
            self.arm_path.note_force(w, sample.t_s)
        self.arm.note_force(w, sample.t_s)

    def _on_pose(self, sample) -> None:
        from glovity.paths.arm import ArmFeedback

        try:
            now = time.monotonic()
            fb = ArmFeedback.from_status(self.arm.status())
            with self._lock:
                path = self.arm_path
                if sample.clutch and not self._clutch:
                    self.arm.resume()
                    self._want_engage = True
                    self.arm_events.append((now, "clutch in"))
                elif not sample.clutch and self._clutch:
                    self._want_engage = False
                    path.disengage("clutch released")
                    self.arm_events.append((now, "clutch out"))
                self._clutch = bool(sample.clutch)
                if self._want_engage and path.state != "force_stop":
                    ok, why = path.engage(now, fb, sample)
                    if ok:
                        self._want_engage = False
                        self.arm_events.append((now, "engaged"))
                cmd = path.step(now, sample, fb)
            if cmd.moving:
                self.arm.set_target_q(cmd.q_rad, now)
                self.arm_steps += 1
        except Exception as exc:  # keep the reader alive; the test reads arm_errors
            self.arm_errors.append(repr(exc))

    # -- stop ----------------------------------------------------------------------------------
    def stop(self) -> None:
        if self.tracker is not None:
            self.tracker.remove_listener(self._on_pose)
        self._stack.close()

    def __enter__(self) -> HostHarness:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
