"""The scripted operator: a person at the rig, simulated inside the twin process.

It acts only as a person does: finger motion into the glove twin's hand model (through the real
firmware), the wrist pose into the tracker channel, and the clutch. It perceives only what a person
would: the forearm servos' positions (what presses on the arm), the glove's ERM duties, and what it
sees (object and robot-hand positions with a per-run misjudgement and per-look noise). It does not
know the tracker-to-robot alignment or the scaling exactly: it closes the loop visually, moving its
wrist so that the robot's fingertip goes where it wants it (a believed alignment, off by a few
degrees, and a proportional correction on what it sees).

`feedback=False` is the same person with the forearm device and the ERMs switched off: contact and
pressing depth are judged by eye, the handover release is on a timer.

    op = Operator(OperatorConfig(task="page-flip", feedback=True, seed=3), senses, body)
    op.step(t_s)   # at rate_hz, t_s on one clock (the world's simulated time)
    op.result      # None while running; then {"success", "failure", "phase", ...}

`senses` (`Senses`) and `body` (`Body`) are small interfaces: the twin process implements them on the
hosted twins and the tracker channel (`TwinSenses`, `TwinBody`), tests in lockstep on the world.
The failure type of a run comes from the world's detector and its truth (peak contact force, where the
object ended), as an observer would classify it: slipped, excessive force stop, dropped, released too
early, no contact, timeout.
"""

from __future__ import annotations

import collections

import logging
import math
from dataclasses import dataclass

import numpy as np

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError
from glovity.world import scenes
from glovity.world.model import PAD_RADIUS_M

log = logging.getLogger(__name__)

FORCE_STOP_N = 40.0  # the arm path's force stop on the twin (lockstep.twin_arm_limits; the sim rig config)
TORQUE_STOP_NM = 8.0
OPERATOR_TASKS = ("page-flip", "handover", "pinch")
FAILURES = ("slipped", "excessive force stop", "dropped", "released too early", "no contact", "timeout")


@dataclass
class OperatorConfig:
    task: str = "page-flip"
    feedback: bool = True  # use the forearm servos and the ERMs (False: eyes and timers only)
    seed: int = 0
    rate_hz: float = bounded(100.0, 10.0, 500.0, "Hz")  # the operator's control loop
    gain_per_s: float = bounded(4.0, 0.1, 20.0, "1/s")  # visual correction of the fingertip error
    reach_speed_m_s: float = bounded(0.12, 0.01, 0.5, "m/s")
    vision_bias_m: float = bounded(0.003, 0.0, 0.05, "m")  # sd of the per-run misjudgement (x, y)
    height_bias_m: float = bounded(0.003, 0.0, 0.05, "m")  # sd of the per-run misjudgement of heights
    vision_noise_m: float = bounded(0.0005, 0.0, 0.02, "m")  # sd of each look
    alignment_error_deg: float = bounded(5.0, 0.0, 45.0, "deg")  # sd of the believed tracker yaw
    press_m: float = bounded(0.003, 0.0, 0.03, "m")  # by eye (feedback off): how deep to press the page
    press_felt_deg: float = bounded(18.0, 0.5, 40.0, "deg")  # by feel: the forearm deflection to press with
    contact_erm: float = bounded(0.02, 0.0, 1.0)  # an ERM duty above this is felt as contact
    contact_felt_deg: float = bounded(1.5, 0.1, 20.0, "deg")  # a forearm change above this is felt
    release_after_s: float = bounded(2.5, 0.1, 30.0, "s")  # feedback off: hold this long, then let go
    pull_felt_deg: float = bounded(3.0, 0.2, 40.0, "deg")  # feedback on: this change in the hold = the pull
    force_stop_n: float = bounded(FORCE_STOP_N, 1.0, 500.0, "N")  # the host's force limit (to name the failure)
    torque_stop_nm: float = bounded(TORQUE_STOP_NM, 0.1, 100.0, "N*m")
    timeout_s: float = bounded(60.0, 1.0, 600.0, "s")  # two page-flip tries take ~30 s

    def validate(self) -> None:
        if self.task not in OPERATOR_TASKS:
            raise ConfigError(f"operator.task: must be one of {', '.join(OPERATOR_TASKS)}, got {self.task!r}")
        check_fields(self, "operator")


class Senses:
    """What the operator perceives. Implementations: TwinSenses (twin process), LockstepSenses (tests)."""

    def felt_deg(self) -> np.ndarray | None:
        """The forearm servos' positions (deg, four), or None without the forearm device."""
        return None

    def erm(self) -> np.ndarray | None:
        """The glove's ERM duties (thumb, index, middle, ring, little), or None without the glove."""
        return None

    def truth(self, what: str) -> np.ndarray:
        """True position (robot base frame) of a site or body name; `see` adds the person's errors."""
        raise NotImplementedError

    def task_status(self) -> dict:
        return {}

    def names(self) -> tuple[str, ...]:
        """The bodies it can see (by name)."""
        return ()

    def ft_truth(self) -> np.ndarray | None:
        """The world's FT300 reading (truth, no bias or noise): only for naming a failure afterwards
        (the peak wrench since the clutch closed is what the host's force stop acts on)."""
        return None


class Body:
    """What the operator moves: the wrist (tracker frame) with the clutch, and the fingers."""

    def wrist(self, position_m, quat_wxyz, clutch: bool) -> None:
        raise NotImplementedError

    def fingers(self, ramp_s: float = 0.4, **pose) -> None:
        """Glove hand-model pose fields (bends_deg, thumb_bend_deg, thumb_rot_deg, pinch_mm)."""
        raise NotImplementedError


def rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# The operator's room (tracker frame, z up) relative to the robot base: p_base = R p_tracker + t.
# The person stands across the table facing the robot; the host's alignment is this transform
# (the twin process reports it in its start-up line, as `glovity arm calibrate-frame` would find it).
TRACKER_YAW_DEG = 90.0
TRACKER_TRANSLATION_M = (-0.55, 0.35, -0.75)
WRIST_START_TRACKER_M = (0.25, 0.9, 1.1)

# Finger poses (the glove's hand model, degrees / mm): what the person does with their hand.
HAND_OPEN = dict(bends_deg=[5.0, 5.0, 5.0, 5.0], thumb_bend_deg=5.0, thumb_rot_deg=5.0, pinch_mm=40.0)
HAND_POINT = dict(bends_deg=[12.0, 90.0, 92.0, 88.0], thumb_bend_deg=2.0, thumb_rot_deg=2.0, pinch_mm=40.0)
HAND_PINCH_READY = dict(bends_deg=[20.0, 60.0, 60.0, 60.0], thumb_bend_deg=15.0, thumb_rot_deg=45.0, pinch_mm=25.0)
HAND_PINCH = dict(bends_deg=[45.0, 60.0, 60.0, 60.0], thumb_bend_deg=35.0, thumb_rot_deg=45.0, pinch_mm=0.0)
HAND_GRASP_READY = dict(bends_deg=[15.0, 15.0, 15.0, 15.0], thumb_bend_deg=10.0, thumb_rot_deg=55.0, pinch_mm=40.0)
HAND_GRASP = dict(bends_deg=[75.0, 75.0, 75.0, 75.0], thumb_bend_deg=40.0, thumb_rot_deg=55.0, pinch_mm=30.0)


class Operator:
    """One task run. See the module docstring."""

    def __init__(self, config: OperatorConfig, senses: Senses, body: Body) -> None:
        config.validate()
        self.cfg = config
        self.senses = senses
        self.body = body
        rng = np.random.default_rng(config.seed + 7919)
        self._rng = rng
        self._bias = np.array(
            [
                rng.normal(0, config.vision_bias_m),
                rng.normal(0, config.vision_bias_m),
                rng.normal(0, config.height_bias_m),
            ]
        )
        # what the person believes the tracker -> robot rotation to be (the true one, off in yaw)
        self.believed_r = rz(TRACKER_YAW_DEG + rng.normal(0, config.alignment_error_deg))
        self.wrist_p = np.array(WRIST_START_TRACKER_M, dtype=float)
        self.wrist_q = np.array([1.0, 0.0, 0.0, 0.0])
        self.clutch = False
        self.phase = "wait"
        self.result: dict | None = None
        self.log: list[tuple[float, str]] = []
        self._t0: float | None = None
        self._t_phase = 0.0
        self._t_last: float | None = None
        self._sp: np.ndarray | None = None  # the fingertip setpoint (robot frame)
        self._goal: np.ndarray | None = None
        self._speed = config.reach_speed_m_s
        self._felt0: np.ndarray | None = None
        self._felt_hold: np.ndarray | None = None
        self.contact_felt = False
        self._ft0: np.ndarray | None = None
        self.peak_force_n = 0.0
        self.peak_torque_nm = 0.0
        self.max_felt_deg = 0.0
        self.max_erm = 0.0
        self._tip = "index_tip"
        self._released_by = ""
        self.attempts = 1
        self.reclutches = 0
        self._follow: collections.deque = collections.deque()  # (t, wrist, seen fingertip) over FOLLOW_WINDOW_S
        self._reclutch_t: float | None = None  # the clutch was opened to re-engage the arm, at this time
        self._clutched_t: float | None = None  # the clutch closed at this time (judging waits FOLLOW_GRACE_S)
        self._plan = {"page-flip": self._page_flip, "handover": self._handover, "pinch": self._pinch}[config.task]

    # -- perception ---------------------------------------------------------------------------
    def see(self, what: str, biased: bool = True) -> np.ndarray:
        """Where the person sees something: truth + the run's misjudgement (for objects) + noise."""
        p = np.asarray(self.senses.truth(what), dtype=float)
        noise = self._rng.normal(0.0, self.cfg.vision_noise_m, 3) if self.cfg.vision_noise_m > 0 else 0.0
        return p + (self._bias if biased else 0.0) + noise

    def felt(self) -> float:
        """How much more (or less) the forearm device presses than when the hand was in free air (deg)."""
        if not self.cfg.feedback:
            return 0.0
        f = self.senses.felt_deg()
        if f is None or self._felt0 is None:
            return 0.0
        return float(np.linalg.norm(np.asarray(f) - self._felt0))

    def erm_index(self) -> float:
        if not self.cfg.feedback:
            return 0.0
        e = self.senses.erm()
        return 0.0 if e is None else float(e[1])

    def _erm_any(self) -> float:
        if not self.cfg.feedback:
            return 0.0
        e = self.senses.erm()
        return 0.0 if e is None else float(np.max(e))

    # -- acting ---------------------------------------------------------------------------------
    def _go(self, phase: str, t: float) -> None:
        self.phase = phase
        self._t_phase = t
        self.log.append((round(t - (self._t0 or t), 3), phase))
        log.info("operator: %s", phase)

    def _move_wrist(self, dt: float) -> None:
        """Move the setpoint toward the goal, and the wrist so the seen fingertip follows the setpoint."""
        if self._sp is None or self._goal is None:
            return
        d = self._goal - self._sp
        n = float(np.linalg.norm(d))
        step = self._speed * dt
        v_sp = d / n * self._speed if n > step and n > 0 else d / dt if dt > 0 else np.zeros(3)
        self._sp = self._goal.copy() if n <= step else self._sp + d / n * step
        seen = self.see(self._tip, biased=False)
        v = v_sp + self.cfg.gain_per_s * (self._sp - seen)
        vn = float(np.linalg.norm(v))
        if vn > 0.4:  # a person's hand has a speed too
            v *= 0.4 / vn
        self.wrist_p = self.wrist_p + self.believed_r.T @ v * dt

    def _at_goal(self, tol_m: float = 0.004) -> bool:
        return self._goal is not None and float(np.linalg.norm(self.see(self._tip, biased=False) - self._goal)) < tol_m

    def step(self, t: float) -> None:
        if self.result is not None:
            self.body.wrist(self.wrist_p, self.wrist_q, self.clutch)
            return
        if self._t0 is None:
            self._t0 = t
            self._t_phase = t
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        ft = self.senses.ft_truth()
        if ft is not None and self.clutch:
            if self._ft0 is None:
                self._ft0 = np.asarray(ft, dtype=float).copy()
            d = np.asarray(ft, dtype=float) - self._ft0
            self.peak_force_n = max(self.peak_force_n, float(np.linalg.norm(d[:3])))
            self.peak_torque_nm = max(self.peak_torque_nm, float(np.linalg.norm(d[3:])))
        if self.cfg.feedback:
            self.max_felt_deg = max(self.max_felt_deg, self.felt())
            self.max_erm = max(self.max_erm, self._erm_any())
        if t - self._t0 > self.cfg.timeout_s:
            self._finish(t, timeout=True)
        elif self._reclutching(t):
            pass  # the clutch is open a moment: the hand waits
        else:
            self._plan(t, dt)
            self._move_wrist(dt)
        self.body.wrist(self.wrist_p, self.wrist_q, self.clutch)

    def _reclutching(self, t: float) -> bool:
        """A person whose robot stops following the hand presses the clutch again.

        The host holds the arm when its input goes stale (the arm resumes only after a re-engage: the
        clutch pressed again); the operator sees the fingertip stand still while its wrist moves on, opens
        the clutch for RECLUTCH_OPEN_S, closes it again and goes on from where the fingertip is. Not after
        a force stop (that ends the run as "excessive force stop"), and at most RECLUTCH_MAX times a run.
        True while the clutch is open."""
        if self._reclutch_t is not None:
            if t - self._reclutch_t < RECLUTCH_OPEN_S:
                return True
            self._reclutch_t = None
            self.clutch = True
            self._sp = self.see(self._tip, biased=False)  # on from where the fingertip is, as at the start
            self._follow.clear()
            self._clutched_t = t
            self.log.append((round(t - (self._t0 or t), 3), f"{self.phase}: clutch again"))
            return False
        if not self.clutch or self.phase in ("wait", "clutch", "done") or self.reclutches >= RECLUTCH_MAX:
            self._follow.clear()
            self._clutched_t = None
            return False
        if self._clutched_t is None:
            self._clutched_t = t
        if t - self._clutched_t < FOLLOW_GRACE_S:
            return False
        self._follow.append((t, self.wrist_p.copy(), self.see(self._tip, biased=False)))
        while self._follow and t - self._follow[0][0] > FOLLOW_WINDOW_S:
            self._follow.popleft()
        t0, w0, s0 = self._follow[0]
        if t - t0 < 0.9 * FOLLOW_WINDOW_S:
            return False
        hand_moved = float(np.linalg.norm(self.wrist_p - w0))
        tip_moved = float(np.linalg.norm(self._follow[-1][2] - s0))
        force_stopped = self.peak_force_n >= self.cfg.force_stop_n or self.peak_torque_nm >= self.cfg.torque_stop_nm
        if hand_moved > FOLLOW_HAND_MOVED_M and tip_moved < FOLLOW_TIP_STILL_M and not force_stopped:
            self.reclutches += 1
            self.clutch = False
            self._reclutch_t = t
            self.log.append((round(t - (self._t0 or t), 3), f"{self.phase}: the arm stopped following; clutch out"))
            log.info(
                "operator: the arm stopped following (hand %.3f m, fingertip %.4f m): clutch again",
                hand_moved,
                tip_moved,
            )
            return True
        return False

    # -- shared phases ------------------------------------------------------------------------
    def _start(self, t: float, hand: dict, then: str) -> bool:
        """wait -> clutch in (the arm follows from here) with the hand in its task pose."""
        if self.phase == "wait":
            self.body.fingers(0.5, **hand)
            self.clutch = False
            self._go("clutch", t)
            return True
        if self.phase == "clutch":
            if t - self._t_phase > 0.8:  # fingers there; close the clutch and start from where the hand is
                self.clutch = True
                self._sp = self.see(self._tip, biased=False)
                self._goal = self._sp.copy()
                self._rebaseline()
                self._go(then, t)
            return True
        return False

    def _rebaseline(self) -> None:
        """A person gets used to a steady pressure: what is felt is the change from now on."""
        if not self.cfg.feedback:
            return  # the forearm device is off: nothing to get used to
        f = self.senses.felt_deg()
        if f is not None:
            self._felt0 = np.asarray(f, dtype=float).copy()

    def _finish(self, t: float, timeout: bool = False) -> None:
        st = self.senses.task_status()
        peak = self.peak_force_n
        failure = None
        if not st.get("success"):
            failure = "timeout" if timeout else self._failure(st, peak)
            if self.peak_force_n >= self.cfg.force_stop_n or self.peak_torque_nm >= self.cfg.torque_stop_nm:
                failure = "excessive force stop"
        self.result = {
            "task": self.cfg.task,
            "feedback": self.cfg.feedback,
            "seed": self.cfg.seed,
            "success": bool(st.get("success")),
            "failure": failure,
            "phase": self.phase,
            "duration_s": round(t - (self._t0 or t), 3),
            "peak_force_n": round(self.peak_force_n, 2),
            "peak_torque_nm": round(self.peak_torque_nm, 3),
            "max_felt_deg": round(self.max_felt_deg, 2),
            "max_erm": round(self.max_erm, 3),
            "contact_felt": self.contact_felt,
            "released_by": self._released_by,
            "attempts": self.attempts,
            "reclutches": self.reclutches,
            "slid_m": getattr(self, "slid_m", None),
            "detector": st,
            "log": self.log,
        }
        self._go("done", t)
        self.clutch = False

    def _failure(self, st: dict, peak: float) -> str:
        task = self.cfg.task
        if task == "page-flip":
            if peak < 2.0:
                return "no contact"
            return "slipped"  # the finger slid over the page without buckling and turning it
        if task == "handover":
            ph = st.get("phase")
            if ph == "dropped":
                return "released too early" if self._released_by else "dropped"
            if ph in ("waiting",):
                return "slipped" if peak >= 2.0 else "no contact"
            return "timeout"
        ph = st.get("phase")
        if ph == "lying":
            return "slipped" if peak >= 2.0 else "no contact"
        return "dropped"

    # -- page flip: reach the album, press with the index, slide back 6-8 cm, lift, flip ---------
    def _page_geometry(self):
        spine = self.see("spine")
        yaw = scenes.ALBUM_YAW_RAD
        u_dir = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # spine -> landing half
        edge_u = -(2 * scenes.ALBUM_HALF_M)
        ztop = spine[2] + scenes.PAGE_HALF_THICKNESS_M  # the page's top surface, as seen
        return spine, u_dir, edge_u, ztop

    def _page_flip(self, t: float, dt: float) -> None:
        if self._start(t, HAND_POINT, "reach"):
            if self.phase != "reach":
                return
        c = self.cfg
        spine, u, edge_u, ztop = self._geom if hasattr(self, "_geom") else self._page_geometry()
        self._geom = (spine, u, edge_u, ztop)
        press_u = edge_u + 0.04  # 4 cm in from the free edge
        tip_contact_z = ztop + PAD_RADIUS_M  # the fingertip (the pad's centre) when the pad touches the page

        def at(uu: float, z: float) -> np.ndarray:
            p = spine + u * uu
            return np.array([p[0], p[1], z])

        ph = self.phase
        if ph == "reach":
            self._speed = c.reach_speed_m_s
            self._goal = at(press_u, tip_contact_z + 0.04)
            if self._at_goal(0.006) or t - self._t_phase > 8.0:
                self._rebaseline()
                self._go("descend", t)
        elif ph == "descend":
            if c.feedback:
                # down slowly until the page is felt (the index ERM or the forearm); what the moving
                # hand feels in free air in the first 0.5 s is the baseline
                # never more than 8 mm below where the page is seen, felt or not
                self._speed = 0.015
                self._goal = at(press_u, tip_contact_z - 0.008)
                if t - self._t_phase < 0.5:
                    self._rebaseline()
                elif self.erm_index() > c.contact_erm or self.felt() > c.contact_felt_deg:
                    self.contact_felt = True
                    self._press_z = float(self._sp[2])
                    self._go("press", t)
                elif self._at_goal(0.0015) and t - self._t_phase > 4.0:
                    self._press_z = float(self._sp[2])  # nothing felt: press where the eyes say
                    self._go("press", t)
            else:
                self._speed = 0.03
                self._goal = at(press_u, tip_contact_z - c.press_m)
                if self._at_goal(0.0015) or t - self._t_phase > 3.0:
                    self._go("press", t)
        elif ph == "press":
            if c.feedback:
                # deeper, slowly, until the press feels as intended, then hold it a moment
                target = c.press_felt_deg * (1.0 + 0.3 * (self.attempts - 1))  # harder on a second try
                if self.felt() < target and not getattr(self, "_pressed", False):
                    self._press_z -= PRESS_RATE_M_S * dt
                else:
                    self._pressed = True
                self._goal = at(press_u, self._press_z)
                done = getattr(self, "_pressed", False) and t - self._t_phase > 0.3 or t - self._t_phase > 2.5
            else:
                done = t - self._t_phase > 0.5
            if done:
                self._pressed = False
                self._go("slide", t)
        elif ph == "slide":
            # back toward the spine at ~4.7 cm/s, the hand at the pressing height, 6 to 8 cm: on until the
            # page is seen standing up in a hump (5 cm), or 8 cm; by feel, easing off when the arm is
            # pressed much harder than intended (the page buckling up)
            self._speed = 0.047
            if not c.feedback and not hasattr(self, "_press_z_eye"):
                self._press_z = tip_contact_z - c.press_m - 0.002 * (self.attempts - 1)
                self._press_z_eye = True
            z = self._press_z
            if c.feedback and self.felt() > 2.0 * c.press_felt_deg:
                self._press_z += PRESS_RATE_M_S * dt
                z = self._press_z
            slid = float(np.dot(self._sp - at(press_u, z), u))
            if slid > 0.025 and self._seen_hump(ztop) < 0.005 and z > tip_contact_z - 0.008:
                # the page is not bunching up: the finger slips over it; press harder (eyes, not feel)
                self._press_z = min(self._press_z, z) - PRESS_RATE_M_S * dt
                z = self._press_z
            self._goal = at(press_u + SLIDE_MAX_M, z)
            self._goal[2] = z
            if self._sp is not None:
                self._sp[2] = z
            slid = float(np.dot(self._sp - at(press_u, z), u))
            if (slid >= SLIDE_MIN_M and self._seen_hump(ztop) >= HUMP_SEEN_M) or slid >= SLIDE_MAX_M - 1e-4:
                self.slid_m = round(slid, 4)
                self._go("lift", t)
        elif ph == "lift":
            # barely off the page (the hump stands ahead of the finger, toward the spine), then sweep at once
            self._speed = 0.05
            self._goal = at(press_u + 0.07, tip_contact_z + SWEEP_CLEARANCE_M)
            if t - self._t_phase > 0.2:
                self._go("sweep", t)
        elif ph == "sweep":
            self._speed = 0.2
            self._goal = at(0.10, tip_contact_z + SWEEP_CLEARANCE_M)
            if self._at_goal(0.01) or t - self._t_phase > 3.0:
                self._go("over", t)
        elif ph == "over":
            self._speed = 0.12
            self._goal = at(0.22, tip_contact_z + 0.03)
            if self._at_goal(0.01) or t - self._t_phase > 2.0:
                self._go("rise", t)
        elif ph == "rise":
            self._speed = 0.15
            self._goal = at(0.22, tip_contact_z + 0.15)
            if self._at_goal(0.01) or t - self._t_phase > 3.0:
                # look: has the page gone over? If not, try once more (as a person would)
                edge = self.see("page_edge")
                turned = float(np.dot(edge - spine, u)) > 0.05
                if turned or self.attempts >= PAGE_FLIP_ATTEMPTS:
                    self._go("watch", t)
                else:
                    self.attempts += 1
                    self.__dict__.pop("_press_z_eye", None)
                    self._go("return", t)
        elif ph == "return":
            self._speed = c.reach_speed_m_s
            self._goal = at(press_u, tip_contact_z + 0.12)
            if self._at_goal(0.01) or t - self._t_phase > 6.0:
                self._go("reach", t)
        elif ph == "watch":
            st = self.senses.task_status()  # the world's detector says whether it counts
            if st.get("success") or t - self._t_phase > 1.5:
                self._finish(t)

    def _seen_hump(self, ztop: float) -> float:
        """How high the page stands above the album, as seen (its segments' highest hinge)."""
        if not hasattr(self, "_segments"):
            self._segments = [n for n in self.senses.names() if n.startswith("page_") and n[5:].isdigit()]
        if not self._segments:
            return 0.0
        return max(float(self.see(n)[2]) for n in self._segments) - ztop

    # -- handover: grasp, carry, hold until the receiver pulls, release ----------------------------
    def _handover(self, t: float, dt: float) -> None:
        self._tip = "palm_centre"
        if self._start(t, HAND_GRASP_READY, "reach"):
            if self.phase != "reach":
                return
        c = self.cfg
        ph = self.phase
        if not hasattr(self, "_toy0"):
            self._toy0 = self.see("toy")
        toy = self._toy0
        grasp = toy + np.array([0.0, 0.0, GRASP_ABOVE_TOY_M])
        if ph == "reach":
            self._speed = c.reach_speed_m_s
            self._goal = grasp + np.array([0.0, 0.0, 0.08])
            if self._at_goal(0.006) or t - self._t_phase > 8.0:
                self._go("lower", t)
        elif ph == "lower":
            self._speed = 0.04
            self._goal = grasp
            if self._at_goal(0.003) or t - self._t_phase > 4.0:
                self.body.fingers(0.8, **HAND_GRASP)
                self._go("grasp", t)
        elif ph == "grasp":
            if t - self._t_phase > 1.2:
                self._go("lift", t)
        elif ph == "lift":
            self._speed = 0.05
            self._goal = grasp + np.array([0.0, 0.0, 0.10])
            if self._at_goal(0.005) or t - self._t_phase > 4.0:
                self._rebaseline()
                self._go("hold", t)
        elif ph == "hold":
            # hold still and wait for the receiver: by feel (the pull on the forearm), or on a timer
            if c.feedback:
                if self.felt() > c.pull_felt_deg:
                    self._released_by = "felt the pull"
                    self.contact_felt = True
                    self.body.fingers(0.3, **HAND_GRASP_READY)
                    self._go("release", t)
            elif t - self._t_phase > c.release_after_s:
                self._released_by = "timer"
                self.body.fingers(0.3, **HAND_GRASP_READY)
                self._go("release", t)
            if t - self._t_phase > 15.0:
                self._finish(t)
        elif ph == "release":
            st = self.senses.task_status()
            if st.get("phase") in ("received", "dropped") or t - self._t_phase > 3.0:
                self._speed = 0.05
                self._goal = self.see(self._tip, biased=False) + np.array([0.0, 0.0, 0.05])
                self._finish(t)

    # -- pinch and carry: the thin card ------------------------------------------------------------
    def _pinch(self, t: float, dt: float) -> None:
        self._tip = "index_tip"
        if self._start(t, HAND_PINCH_READY, "reach"):
            if self.phase != "reach":
                return
        c = self.cfg
        ph = self.phase
        if not hasattr(self, "_card0"):
            self._card0 = self.see("card")
        card = self._card0
        down = card + np.array([0.0, 0.0, PAD_RADIUS_M + scenes.CARD_HALF_M[2] - 0.001])
        if ph == "reach":
            self._speed = c.reach_speed_m_s
            self._goal = down + np.array([0.0, 0.0, 0.05])
            if self._at_goal(0.006) or t - self._t_phase > 8.0:
                self._rebaseline()
                self._go("lower", t)
        elif ph == "lower":
            self._speed = 0.02
            self._goal = down
            if c.feedback and (self.erm_index() > c.contact_erm or self.felt() > c.contact_felt_deg):
                self.contact_felt = True
                self._goal = self._sp.copy()
                self.body.fingers(0.8, **HAND_PINCH)
                self._go("pinch", t)
            elif self._at_goal(0.002) or t - self._t_phase > 4.0:
                self.body.fingers(0.8, **HAND_PINCH)
                self._go("pinch", t)
        elif ph == "pinch":
            if t - self._t_phase > 1.2:
                self._go("lift", t)
        elif ph == "lift":
            self._speed = 0.04
            self._goal = down + np.array([0.0, 0.0, 0.08])
            if self._at_goal(0.005) or t - self._t_phase > 4.0:
                self._go("carry", t)
        elif ph == "carry":
            self._speed = 0.05
            self._goal = down + np.array([0.0, 0.15, 0.08])
            st = self.senses.task_status()
            if st.get("success") or self._at_goal(0.006) or t - self._t_phase > 6.0:
                self._finish(t)


PRESS_RATE_M_S = 0.005  # how fast the press deepens by feel (slow: what is felt comes ~0.1 s late)
SLIDE_MIN_M = 0.06  # the paper's slide: 6 to 8 cm back toward the spine
SLIDE_MAX_M = 0.08
HUMP_SEEN_M = 0.05  # the page seen standing this high: enough to sweep over
# Re-engaging an arm that stopped following (the host holds it after a stale input): the wrist moved this
# much within the window while the seen fingertip stood still; the clutch open this long; this often a run.
# Judged only FOLLOW_GRACE_S after the clutch closed (the host takes a moment to engage the arm).
FOLLOW_WINDOW_S = 0.8
FOLLOW_HAND_MOVED_M = 0.04
FOLLOW_TIP_STILL_M = 0.003
FOLLOW_GRACE_S = 1.0
RECLUTCH_OPEN_S = 0.25
RECLUTCH_MAX = 6
PAGE_FLIP_ATTEMPTS = 2  # a person who sees the page still lying there tries once more
SWEEP_CLEARANCE_M = 0.0015  # the pad this far above the page while it sweeps the hump over the spine
GRASP_ABOVE_TOY_M = 0.14  # palm centre above the toy's centre when the fingers close around its top (fingers 0.12 m)


# -- where a run starts: the robot in the task's ready pose --------------------------------------------


def ready_hand_targets(task: str) -> tuple[int, ...]:
    """RH56 targets of the hand at the start (what the operator's start pose retargets to, roughly)."""
    from glovity.world.scripts import PAGE_FLIP_HAND

    if task == "page-flip":
        return PAGE_FLIP_HAND
    return (1000, 1000, 1000, 1000, 1000, 1000)


def ready_pose(task: str, seed: int) -> tuple[str, np.ndarray]:
    """(site, 4x4 pose in the base frame) the arm starts at for a task: above the work, hand ready."""
    from glovity.world.scripts import fingertip_orientation

    t = np.eye(4)
    if task == "page-flip":
        h = scenes.page_raise_m(seed)
        ztop = scenes.PAD_THICKNESS_M + scenes.ALBUM_BASE_THICKNESS_M + h + 2 * scenes.PAGE_HALF_THICKNESS_M
        xs, ys = scenes.ALBUM_SPINE_XY_M
        c, s = math.cos(scenes.ALBUM_YAW_RAD), math.sin(scenes.ALBUM_YAW_RAD)
        u0 = -(2 * scenes.ALBUM_HALF_M) + 0.04
        t[:3, :3] = fingertip_orientation(math.radians(45.0), scenes.ALBUM_YAW_RAD)
        t[:3, 3] = (xs + c * u0, ys + s * u0 + 0.03, ztop + 0.10)
        return "index_tip", t
    # handover and pinch: the palm down over the object, the fingers pointing down
    x, y = scenes.TOY_START_M if task == "handover" else scenes.CARD_START_M
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = (x + 0.03, y, 0.25)
    return "palm_centre", t


def ready_joints(world, task: str) -> np.ndarray:
    """Joints of the task's ready pose (numeric IK from home; the hand must already be in its pose)."""
    from glovity.world import ik
    from glovity.world.scripts import tcp_offset_of
    from glovity.world.world import HOME_Q_RAD

    site, pose = ready_pose(task, world.config.seed)
    world.set_hand_targets(ready_hand_targets(task))
    world.advance(0.6)
    tcp = tcp_offset_of(world, site)
    return ik.solve(pose, np.array(HOME_Q_RAD), tcp, max_iter=500)
