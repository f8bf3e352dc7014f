"""Scenes (MJCF fragments), their scripted helpers and their success detectors.

page-flip  an open album (two 300 x 300 mm halves) on a 6 cm compliant pad; the half the robot works on
           stands `raise_m` (0-5 cm, drawn from the seed) higher than the half the page lands on. The page
           is a chain of hinged segments (see README, "The page"). Success: the page turned over the spine.
handover   a toy on the table; once it is held up, a scripted receiver pulls it with `pull_force_n` after
           `pull_delay_s`. Success: the hand let go only after the pull began, and the receiver has it.
pinch      an envelope-thin card (2.5 mm) lying flat. Success: lifted 5 cm and carried 10 cm while touched
           by the thumb and a finger.
probe      the consistency fixture: a 200 x 200 mm plate on a vertical spring of known stiffness and
           friction (its geom has contact priority, so its friction is the one in effect; no task, its
           detector never reports success).

A detector's `update(world_data)` runs on the world thread every `DETECT_EVERY_STEPS` steps; `status()`
returns a plain dict, safe to read from any thread.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

STANDARD_GRAVITY_MPS2 = 9.80665
DETECT_EVERY_STEPS = 10

# page-flip geometry (world = UR base frame)
ALBUM_HALF_M = 0.15  # each half is 300 x 300 mm
# The album's own frame: origin on the pad's top under the spine, local +x toward the half the page lands
# on, local y along the spine, z up. It is turned +90 deg about z in the world, so the spine runs along
# the world x axis (radially from the robot) and the page is turned from world -y toward +y: the sweep
# keeps the hand at one distance from the base, away from the shoulder singularity.
ALBUM_SPINE_XY_M = (-0.50, -0.15)
ALBUM_YAW_RAD = math.pi / 2
PAD_THICKNESS_M = 0.06
ALBUM_BASE_THICKNESS_M = 0.02  # the landing half
ALBUM_MASS_KG = 1.2
PAGE_MASS_KG = 0.04
PAGE_HALF_THICKNESS_M = 0.001
PAGE_HINGE_STIFFNESS_NM_RAD = 0.02  # bending stiffness of the page, per hinge
PAGE_HINGE_DAMPING = 0.002
PAGE_HINGE_ARMATURE = 1e-5
PAGE_FRICTION = 0.5  # page on page
FLIPPED_ANGLE_DEG = 150.0  # spine -> free edge direction turned this far from lying flat
FLIP_HOLD_S = 0.3

# handover
TOY_SIZE_M = (0.03, 0.03, 0.045)  # half sizes
TOY_MASS_KG = 0.12
TOY_START_M = (-0.52, -0.13)
RECEIVER_M = (-0.45, 0.20, 0.30)  # where the receiver's hand takes the toy to
HELD_HEIGHT_M = 0.05
RELEASE_AFTER_S = 0.15  # no hand contact for this long = released

# pinch
CARD_HALF_M = (0.045, 0.03, 0.00125)
CARD_MASS_KG = 0.01
CARD_START_M = (-0.52, -0.13)
LIFT_M = 0.05
CARRY_M = 0.10


def page_raise_m(seed: int) -> float:
    """The page-flip album's raised side, 0..5 cm, drawn from the seed."""
    return float(np.random.default_rng(seed).uniform(0.0, 0.05))


@dataclass
class SceneXml:
    bodies: str
    equality: str = ""


def _v(*xs) -> str:
    return " ".join(f"{float(x):.6g}" for x in xs)


def scene_xml(config) -> SceneXml:
    return {
        "page-flip": _page_flip_xml,
        "handover": _handover_xml,
        "pinch": _pinch_xml,
        "probe": _probe_xml,
    }[config.task](config)


def _probe_xml(config) -> SceneXml:
    m = 0.2
    k = config.probe_stiffness_n_m
    c = 2 * 0.7 * math.sqrt(k * m)
    top = PROBE_TOP_Z_M
    return SceneXml(
        f"""    <geom name="probe_stand" class="env" type="box" size="0.1 0.1 {(top - 0.04) / 2:g}" pos="{_v(PROBE_X_M, PROBE_Y_M, (top - 0.04) / 2)}" rgba="0.4 0.4 0.4 1" contype="0" conaffinity="0"/>
    <body name="probe" pos="{_v(PROBE_X_M, PROBE_Y_M, top - 0.005)}">
      <joint name="probe_z" type="slide" axis="0 0 1" stiffness="{k:g}" damping="{c:g}" springref="{m * STANDARD_GRAVITY_MPS2 / k:g}" range="-0.05 0.02"/>
      <geom name="probe_plate" class="env" type="box" size="0.1 0.1 0.005" mass="{m:g}" friction="{config.probe_friction:g} 0.01 0.001" priority="1" rgba="0.3 0.6 0.4 1"/>
    </body>"""
    )


PROBE_X_M = -0.50
PROBE_Y_M = -0.13
PROBE_TOP_Z_M = 0.10  # the plate's top at rest under gravity


def _page_flip_xml(config) -> SceneXml:
    h = page_raise_m(config.seed)
    k = config.pad_stiffness_n_m
    m = ALBUM_MASS_KG
    c = 2 * 0.7 * math.sqrt(k * (m + PAGE_MASS_KG))
    near_t = ALBUM_BASE_THICKNESS_M
    far_t = ALBUM_BASE_THICKNESS_M + h
    xs, ys = ALBUM_SPINE_XY_M
    cy, sy = math.cos(ALBUM_YAW_RAD / 2), math.sin(ALBUM_YAW_RAD / 2)
    # album body origin: the pad's top, under the spine
    far_c = (-ALBUM_HALF_M, 0.0, far_t / 2)
    near_c = (ALBUM_HALF_M, 0.0, near_t / 2)
    n = config.page_segments
    seg = 2 * ALBUM_HALF_M / n
    seg_m = PAGE_MASS_KG / n
    page = []
    ind = "        "
    # Segment i lies from its hinge toward -x; each next segment hangs at the previous one's end.
    for i in range(n):
        pos = _v(0, 0, far_t + PAGE_HALF_THICKNESS_M + 0.0002) if i == 0 else _v(-seg, 0, 0)
        rng = "-0.35 3.6" if i == 0 else "-2.6 2.6"
        stiff = 0.0 if i == 0 else PAGE_HINGE_STIFFNESS_NM_RAD
        page.append(
            f'{ind}<body name="page_{i}" pos="{pos}">\n'
            f'{ind}  <joint name="page_hinge_{i}" type="hinge" axis="0 1 0" range="{rng}" stiffness="{stiff:g}" '
            f'damping="{PAGE_HINGE_DAMPING:g}" armature="{PAGE_HINGE_ARMATURE:g}"/>\n'
            f'{ind}  <geom name="page_{i}_g" class="object" type="box" size="{_v(seg / 2 - 0.0004, ALBUM_HALF_M - 0.004, PAGE_HALF_THICKNESS_M)}" '
            f'pos="{_v(-seg / 2, 0, 0)}" mass="{seg_m:g}" friction="{PAGE_FRICTION:g} 0.005 0.0005" '
            f'rgba="{0.96 - 0.02 * (i % 2):g} 0.94 0.86 1"/>\n'
        )
        ind += "  "
    page.append(f'{ind}<site name="page_edge" pos="{_v(-seg, 0, 0)}" size="0.004" rgba="1 0 0 1"/>\n')
    for _ in range(n):
        ind = ind[:-2]
        page.append(f"{ind}</body>\n")
    bodies = f"""    <geom name="pad" class="env" type="box" size="{_v(2 * ALBUM_HALF_M + 0.02, ALBUM_HALF_M + 0.02, PAD_THICKNESS_M / 2)}" pos="{_v(xs, ys, PAD_THICKNESS_M / 2)}" quat="{_v(cy, 0, 0, sy)}" rgba="0.85 0.8 0.3 1" contype="0" conaffinity="0"/>
    <body name="album" pos="{_v(xs, ys, PAD_THICKNESS_M)}" quat="{_v(cy, 0, 0, sy)}">
      <joint name="album_pad" type="slide" axis="0 0 1" stiffness="{k:g}" damping="{c:g}" springref="{(m + PAGE_MASS_KG) * STANDARD_GRAVITY_MPS2 / k:g}" range="-0.04 0.02"/>
      <geom name="album_far" class="env" type="box" size="{_v(ALBUM_HALF_M, ALBUM_HALF_M, far_t / 2)}" pos="{_v(*far_c)}" mass="{m * 0.6:g}" friction="{PAGE_FRICTION:g} 0.005 0.0005" rgba="0.45 0.2 0.15 1"/>
      <geom name="album_near" class="env" type="box" size="{_v(ALBUM_HALF_M, ALBUM_HALF_M, near_t / 2)}" pos="{_v(*near_c)}" mass="{m * 0.4:g}" friction="{PAGE_FRICTION:g} 0.005 0.0005" rgba="0.5 0.25 0.18 1"/>
      <site name="spine" pos="{_v(0, 0, far_t + PAGE_HALF_THICKNESS_M)}" size="0.004"/>
{"".join(page)}    </body>"""
    return SceneXml(bodies)


def _handover_xml(config) -> SceneXml:
    rng = np.random.default_rng(config.seed)
    x, y = TOY_START_M[0] + rng.uniform(-0.02, 0.02), TOY_START_M[1] + rng.uniform(-0.02, 0.02)
    hx, hy, hz = TOY_SIZE_M
    return SceneXml(
        f"""    <body name="toy" pos="{_v(x, y, hz + 0.0005)}">
      <freejoint name="toy_free"/>
      <geom name="toy_g" class="object" type="box" size="{_v(hx, hy, hz)}" mass="{TOY_MASS_KG:g}" friction="1.0 0.01 0.001" rgba="0.9 0.3 0.3 1"/>
      <geom name="toy_head" class="object" type="sphere" size="0.025" pos="0 0 {hz + 0.02:g}" mass="0.02" rgba="0.95 0.75 0.3 1"/>
    </body>
    <site name="receiver" pos="{_v(*RECEIVER_M)}" size="0.02" rgba="0.2 0.4 1 0.4"/>"""
    )


def _pinch_xml(config) -> SceneXml:
    rng = np.random.default_rng(config.seed)
    x, y = CARD_START_M[0] + rng.uniform(-0.02, 0.02), CARD_START_M[1] + rng.uniform(-0.02, 0.02)
    yaw = rng.uniform(-0.3, 0.3)
    return SceneXml(
        f"""    <body name="card" pos="{_v(x, y, CARD_HALF_M[2] + 0.0003)}" euler="0 0 {yaw:g}">
      <freejoint name="card_free"/>
      <geom name="card_g" class="object" type="box" size="{_v(*CARD_HALF_M)}" mass="{CARD_MASS_KG:g}" friction="0.7 0.005 0.0005" rgba="0.95 0.95 0.98 1"/>
    </body>"""
    )


# --------------------------------------------------------------------------------------------
# Detectors and scripted helpers. They get (model, data) on the world thread, under its lock.


class Detector:
    """Base: `update(m, d)` on the world thread; `status()` from anywhere."""

    task = "none"

    def __init__(self, model) -> None:
        self._lock = threading.Lock()
        self._status: dict = {"task": self.task, "success": False, "phase": "idle"}

    def update(self, m, d) -> None:  # pragma: no cover - overridden
        pass

    def before_step(self, m, d) -> None:
        """Scripted actors (the handover receiver) set their forces here, every step."""

    def status(self) -> dict:
        with self._lock:
            return dict(self._status)

    def _set(self, **kw) -> None:
        with self._lock:
            self._status.update(kw)


def _ids(model, kind, names):
    import mujoco

    return np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=int)


def _hand_geoms(model) -> np.ndarray:
    """Every geom on a body below the FT300's tool side (the hand and its pads)."""
    import mujoco

    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "rh56")
    out = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        while b > 0 and b != root:
            b = int(model.body_parentid[b])
        if b == root:
            out.append(g)
    return np.array(out, dtype=int)


def contacts_between(d, geoms_a: np.ndarray, geoms_b: np.ndarray) -> int:
    """Number of active contacts between any geom of a and any geom of b."""
    n = d.ncon
    if n == 0:
        return 0
    g = d.contact.geom[:n]
    in_a0, in_b1 = np.isin(g[:, 0], geoms_a), np.isin(g[:, 1], geoms_b)
    in_a1, in_b0 = np.isin(g[:, 1], geoms_a), np.isin(g[:, 0], geoms_b)
    return int(np.count_nonzero((in_a0 & in_b1) | (in_a1 & in_b0)))


class ProbeDetector(Detector):
    task = "probe"

    def update(self, m, d) -> None:
        self._set(phase="fixture")


class PageFlipDetector(Detector):
    """Flipped: the spine -> free edge direction has turned past FLIPPED_ANGLE_DEG (flat = 0, over = 180)
    and stayed there for FLIP_HOLD_S. Also reports the page's largest lift off the stack so far."""

    task = "page-flip"

    def __init__(self, model) -> None:
        import mujoco

        super().__init__(model)
        self._spine = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "spine")
        self._album = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "album")
        self._edge = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "page_edge")
        n = sum(
            1
            for i in range(model.nbody)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or "").startswith("page_")
        )
        self._segs = _ids(model, mujoco.mjtObj.mjOBJ_BODY, [f"page_{i}" for i in range(n)])
        self._since: float | None = None
        self._max_lift = 0.0
        self._max_angle = 0.0
        self._status.update(angle_deg=0.0, max_angle_deg=0.0, lift_m=0.0, max_lift_m=0.0, flipped_at_s=None)

    def update(self, m, d) -> None:
        s = d.site_xpos[self._spine]
        e = d.site_xpos[self._edge]
        v = d.xmat[self._album].reshape(3, 3).T @ (e - s)  # in the album's frame
        # flat: the edge lies toward the album's -x of the spine; turned over: toward +x
        angle = math.degrees(math.atan2(v[2], -v[0]))
        if angle < -90.0:
            angle += 360.0
        lift = float(np.max(d.xpos[self._segs, 2]) - s[2])
        self._max_lift = max(self._max_lift, lift)
        self._max_angle = max(self._max_angle, angle)
        st = self.status()
        success = st["success"]
        flipped_at = st["flipped_at_s"]
        if angle >= FLIPPED_ANGLE_DEG:
            if self._since is None:
                self._since = d.time
            if not success and d.time - self._since >= FLIP_HOLD_S:
                success, flipped_at = True, float(d.time)
        else:
            self._since = None
        phase = "flipped" if success else ("lifted" if self._max_lift > 0.02 else "flat")
        self._set(
            angle_deg=angle,
            max_angle_deg=self._max_angle,
            lift_m=lift,
            max_lift_m=self._max_lift,
            success=success,
            flipped_at_s=flipped_at,
            phase=phase,
        )


class HandoverDetector(Detector):
    """Phases: waiting -> held (lifted HELD_HEIGHT_M with hand contact) -> pulling (the receiver pulls after
    pull_delay_s) -> received (success: let go after the pull began) | dropped (let go before it)."""

    task = "handover"

    def __init__(self, model, pull_force_n: float, pull_delay_s: float) -> None:
        import mujoco

        super().__init__(model)
        self.pull_force_n = pull_force_n
        self.pull_delay_s = pull_delay_s
        self._toy = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "toy")
        self._toy_geoms = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] == self._toy], dtype=int)
        self._hand = _hand_geoms(model)
        self._receiver = np.array(model.site_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "receiver")])
        self._mass = float(model.body_subtreemass[self._toy])
        self._toy_dof = int(model.jnt_dofadr[model.body_jntadr[self._toy]])
        self._phase = "waiting"
        self._held_at: float | None = None
        self._pull_at: float | None = None
        self._last_touch: float | None = None
        self._status.update(phase="waiting", pull_started_s=None, released_s=None, pull_force_n=0.0)

    def before_step(self, m, d) -> None:
        f = np.zeros(6)
        if self._phase == "pulling" and self._pull_at is not None:
            # the pull ramps up over 0.2 s toward the receiver, horizontally
            toward = self._receiver - d.xipos[self._toy]
            toward[2] = 0.0
            norm = np.linalg.norm(toward)
            ramp = min(1.0, (d.time - self._pull_at) / 0.2)
            if norm > 1e-6:
                f[:3] = toward / norm * self.pull_force_n * ramp
        elif self._phase == "received":
            # the receiver holds it: a damped spring to its hand plus its weight
            err = self._receiver - d.xipos[self._toy]
            vel = d.qvel[self._toy_dof : self._toy_dof + 3]  # free joint: linear velocity, world axes
            f[:3] = 60.0 * err - 8.0 * vel + np.array([0, 0, self._mass * STANDARD_GRAVITY_MPS2])
        d.xfrc_applied[self._toy] = f

    def update(self, m, d) -> None:
        t = float(d.time)
        touching = contacts_between(d, self._hand, self._toy_geoms) > 0
        if touching:
            self._last_touch = t
        z = float(d.xipos[self._toy][2])
        lifted = z > TOY_SIZE_M[2] + HELD_HEIGHT_M
        released = self._last_touch is not None and t - self._last_touch >= RELEASE_AFTER_S
        ph = self._phase
        kw: dict = {}
        if ph == "waiting" and touching and lifted:
            ph, self._held_at = "held", t
        elif ph == "held":
            if released:
                ph = "dropped"
                kw["released_s"] = t
            elif t - self._held_at >= self.pull_delay_s:
                ph, self._pull_at = "pulling", t
                kw["pull_started_s"] = t
                kw["pull_force_n"] = self.pull_force_n
        elif ph == "pulling" and released:
            ph = "received"
            kw["released_s"] = t
        self._phase = ph
        self._set(phase=ph, success=ph == "received", toy_z_m=z, touching=touching, **kw)


class PinchDetector(Detector):
    """Success: the card is LIFT_M above where it lay and CARRY_M away horizontally while the thumb and
    another finger touch it."""

    task = "pinch"

    def __init__(self, model) -> None:
        import mujoco

        super().__init__(model)
        self._card = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "card")
        self._card_geoms = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] == self._card], dtype=int)
        thumb = {"thumb_dist_g", "thumb_pad", "thumb_prox_g"}
        hand = _hand_geoms(model)
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) for g in hand]
        self._thumb = np.array([g for g, n in zip(hand, names) if n in thumb], dtype=int)
        self._fingers = np.array([g for g, n in zip(hand, names) if n not in thumb], dtype=int)
        self._start: np.ndarray | None = None
        self._status.update(phase="lying", lift_m=0.0, carry_m=0.0)

    def update(self, m, d) -> None:
        p = np.array(d.xipos[self._card])
        if self._start is None:
            self._start = p.copy()
        lift = float(p[2] - self._start[2])
        carry = float(np.linalg.norm(p[:2] - self._start[:2]))
        pinched = (
            contacts_between(d, self._thumb, self._card_geoms) > 0
            and contacts_between(d, self._fingers, self._card_geoms) > 0
        )
        st = self.status()
        success = st["success"] or (pinched and lift >= LIFT_M and carry >= CARRY_M)
        phase = "carried" if success else ("lifted" if pinched and lift > 0.01 else ("pinched" if pinched else "lying"))
        self._set(phase=phase, success=success, lift_m=lift, carry_m=carry, pinched=pinched)


def make_detector(config, model) -> Detector:
    if config.task == "page-flip":
        return PageFlipDetector(model)
    if config.task == "handover":
        return HandoverDetector(model, config.pull_force_n, config.pull_delay_s)
    if config.task == "pinch":
        return PinchDetector(model)
    return ProbeDetector(model)
