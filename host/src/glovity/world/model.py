"""The world's MJCF, generated from our own numbers: UR5e (DH table), FT300, RH56, table, scene.

Frames (all right-handed, metres):
- world = the UR5e *base* frame (the frame `getActualTCPPose` reports in), z up; the table top is
  z = 0 and the robot stands on it at the origin.
- link bodies `ur_link1..6`: body i is DH frame i-1 turned by q_i about its z, so MuJoCo's own
  chain of body transforms computes the same flange pose as `kinematics.fk` (tested).
- site `flange`: DH frame 6 (the tool flange), in `ur_link6`.
- site `ft300`: the FT300 measuring origin, `FT300_ORIGIN_Z_M` along the flange z (the sensor's
  tool face), axes = flange axes (FT300 +Z toward the tool; +X: the connector is assumed mounted
  on the flange's -X side, so +X points away from it). The MuJoCo `force`/`torque` sensors sit here.
- body `rh56`: the hand frame = the FT300 frame: x across the fingers (index at +x, little at -x),
  -y the palm (volar) side, z along the fingers.

Collision bits (contype/conaffinity): 1 static environment, 2 arm links, 4 hand, 8 loose objects.
Environment collides with everything, the hand and the arm with the environment and objects,
objects with everything but each other (the page's segments do not touch one another).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from glovity.devices.arm.kinematics import UR5E_DH

# --- UR5e ---------------------------------------------------------------------------------
# Link masses (kg) and centres of mass (m, in DH frame i), Universal Robots' published table.
UR5E_LINK_MASS_KG = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
UR5E_LINK_COM_M = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
UR5E_LINK_RADIUS_M = (0.06, 0.054, 0.04, 0.035, 0.035, 0.032)
UR5E_JOINT_LIMIT_RAD = 2 * math.pi  # +-360 deg on every joint of the e-Series


@dataclass(frozen=True)
class ArmGains:
    """Joint servo of the simulated UR5e: tau = kp (q* - q) + kv (qd* - qd) + gravity/Coriolis feedforward.

    kp in N*m/rad, kv in N*m*s/rad, armature (reflected rotor inertia) in kg*m^2, per joint
    (base, shoulder, elbow, wrist 1-3). With the feedforward the only tracking error left comes
    from inertia and contact: a 10 N contact 0.8 m out bends the shoulder by 10*0.8/kp = 1 mrad.
    kv is near critical damping for the armature plus the link inertia.
    """

    kp: tuple[float, ...] = (8000.0, 8000.0, 5000.0, 2000.0, 2000.0, 2000.0)
    kv: tuple[float, ...] = (300.0, 300.0, 160.0, 50.0, 50.0, 50.0)
    armature: tuple[float, ...] = (1.0, 1.0, 0.5, 0.2, 0.2, 0.2)
    torque_limit_nm: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # UR5e joint sizes 3/3/3/1/1/1


# --- FT300 ----------------------------------------------------------------------------------
FT300_RADIUS_M = 0.0375
FT300_HEIGHT_M = 0.0375
FT300_ORIGIN_Z_M = FT300_HEIGHT_M  # measuring origin at the tool face (UNCONFIRMED; the manual's drawing)
FT300_MASS_KG = 0.300
FT300_TOOL_SIDE_FRACTION = 0.5  # share of the sensor's mass below the measuring origin

# --- RH56 (right hand) ------------------------------------------------------------------------
# Register order: 0 little, 1 ring, 2 middle, 3 index, 4 thumb bend, 5 thumb rotation.
RH56_DOF_NAMES = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rot")
FINGERS = ("little", "ring", "middle", "index")
FINGER_X_M = {"little": -0.0285, "ring": -0.0095, "middle": 0.0095, "index": 0.0285}
FINGER_LEN_M = {"little": (0.038, 0.034), "ring": (0.044, 0.038), "middle": (0.046, 0.040), "index": (0.044, 0.038)}
FINGER_RADIUS_M = 0.0075
PALM_HALF_M = (0.042, 0.016, 0.048)  # x, y, z half sizes
PALM_BASE_Z_M = 0.012  # wrist adapter between the FT300 tool face and the palm
# Proximal joint flexion at register 0 (closed); the distal joint follows by the coupling ratio,
# like the RH56's linkage (ratio UNCONFIRMED; total 157.7 deg per the 19-176.7 deg range).
FINGER_PROX_MAX_RAD = 1.29
FINGER_COUPLING = 1.13
THUMB_BEND_MAX_RAD = 0.58  # MCP; IP coupled 1:1 (total 66.6 deg, the -13..53.6 deg range)
THUMB_BEND_COUPLING = 1.0
THUMB_ROT_MAX_RAD = math.radians(75.0)  # 90..165 deg
HAND_MASS_KG = {"palm": 0.36, "finger_prox": 0.018, "finger_dist": 0.012, "thumb_base": 0.03, "thumb_prox": 0.02}
# Fingertip force-sensing pad: a sphere on the volar side of the distal link's end, proud of the
# link so it is what touches; the `<finger>_tip` site is its centre (a surface is touched PAD_RADIUS_M
# below it). A MuJoCo touch sensor (site slightly larger than the pad) sums its contacts' normal force.
PAD_RADIUS_M = 0.0085
PAD_OFFSET_M = 0.003
RANGE_MARGIN_RAD = 0.05  # joint limits just outside the actuated range: soft limits do not eat the ends
FINGER_KP = 60.0  # N*m/rad: lead-screw fingers barely yield to a fingertip load
FINGER_DAMPING = 0.4
FINGER_ARMATURE = 0.002
FINGER_FORCE_LIMIT_NM = 3.0

TASKS = ("page-flip", "handover", "pinch", "probe")

# Named cameras for the recorder: a fixed scene view (the paper's RealSense) and a wrist view.
CAMERAS = ("scene", "top", "wrist")


@dataclass(frozen=True)
class WorldConfig:
    task: str = "page-flip"
    seed: int = 0
    timestep_s: float = 0.001  # 1 kHz physics (the RTDE twin runs at 500 Hz on top)
    gains: ArmGains = field(default_factory=ArmGains)
    # probe scene (the consistency checks): a plate on a vertical spring
    probe_stiffness_n_m: float = 800.0
    probe_friction: float = 0.6
    # page flip
    pad_stiffness_n_m: float = 3000.0  # the 6 cm sponge under the album
    page_segments: int = 8
    # handover
    pull_force_n: float = 8.0
    pull_delay_s: float = 1.5

    def validate(self) -> None:
        from glovity.errors import ConfigError

        if self.task not in TASKS:
            raise ConfigError(f"world.task: must be one of {', '.join(TASKS)}, got {self.task!r}")
        if not 1e-4 <= self.timestep_s <= 0.002:
            raise ConfigError(f"world.timestep_s: must be 0.0001..0.002 s (500 Hz or faster), got {self.timestep_s}")
        for name in ("probe_stiffness_n_m", "pad_stiffness_n_m", "pull_force_n"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"world.{name}: must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.probe_friction <= 2.0:
            raise ConfigError(f"world.probe_friction: must be 0..2, got {self.probe_friction}")
        if not 3 <= self.page_segments <= 20:
            raise ConfigError(f"world.page_segments: must be 3..20, got {self.page_segments}")
        if not 0.0 <= self.pull_delay_s <= 30.0:
            raise ConfigError(f"world.pull_delay_s: must be 0..30 s, got {self.pull_delay_s}")


def _v(*xs) -> str:
    return " ".join(f"{float(x):.6g}" for x in xs)


def _quat_rx(alpha: float) -> str:
    return _v(math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)


def _arm_xml(g: ArmGains) -> str:
    """Nested bodies for the six links; inertials from the DH table's masses and centres of mass."""
    out = []
    indent = "    "
    for i, p in enumerate(UR5E_DH):
        n = i + 1
        prev = UR5E_DH[i - 1] if i else None
        pos = "0 0 0" if prev is None else _v(prev.a_m, 0.0, prev.d_m)
        quat = "1 0 0 0" if prev is None else _quat_rx(prev.alpha_rad)
        # Centre of mass: DH frame i = this body's frame * Tz(d) Tx(a) Rx(alpha).
        c = np.asarray(UR5E_LINK_COM_M[i])
        ca, sa = math.cos(p.alpha_rad), math.sin(p.alpha_rad)
        rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        com = np.array([p.a_m, 0.0, p.d_m]) + rx @ c
        m = UR5E_LINK_MASS_KG[i]
        r = UR5E_LINK_RADIUS_M[i]
        length = math.hypot(p.a_m, p.d_m)
        i_perp = m * (3 * r * r + length * length) / 12 + m * r * r / 4
        i_ax = m * r * r / 2
        # the base joint's housing stands in the base: no contacts with the table under it
        no_touch = ' contype="0" conaffinity="0"' if n == 1 else ""  # (and its link column)
        geoms = [
            f'<geom name="ur_j{n}" class="arm" type="cylinder" size="{_v(r, r * 1.05)}" '
            f'rgba="0.35 0.55 0.75 1"{no_touch}/>'
        ]
        if length > 1e-6:
            geoms.append(
                f'<geom name="ur_l{n}" class="arm" type="capsule" size="{_v(r * 0.85)}" '
                f'fromto="0 0 0 {_v(p.a_m, 0.0, p.d_m)}" rgba="0.82 0.84 0.86 1"{no_touch}/>'
            )
        out.append(
            f'{indent * (n + 1)}<body name="ur_link{n}" pos="{pos}" quat="{quat}">\n'
            f'{indent * (n + 2)}<joint name="ur_q{n}" class="arm" armature="{g.armature[i]:g}"/>\n'
            f'{indent * (n + 2)}<inertial pos="{_v(*com)}" mass="{m:g}" diaginertia="{_v(i_perp, i_perp, i_ax)}"/>\n'
            + "".join(f"{indent * (n + 2)}{x}\n" for x in geoms)
        )
    last = UR5E_DH[-1]
    flange = (
        f'{indent * 8}<site name="flange" pos="{_v(last.a_m, 0.0, last.d_m)}" quat="{_quat_rx(last.alpha_rad)}" '
        f'size="0.005" rgba="1 0 0 1"/>\n' + f'{indent * 8}<camera name="wrist" pos="{_v(0.0, 0.09, last.d_m + 0.02)}" '
        f'xyaxes="-1 0 0 0 -0.5 0.866" fovy="70"/>\n'
        + f'{indent * 8}<body name="ft300" pos="{_v(last.a_m, 0.0, last.d_m)}">\n'
        + _ft300_and_hand_xml(indent * 9)
        + f"{indent * 8}</body>\n"
    )
    closes = "".join(f"{indent * (n + 1)}</body>\n" for n in range(6, 0, -1))
    return "".join(out) + flange + closes


def _ft300_and_hand_xml(ind: str) -> str:
    m_tool = FT300_MASS_KG * FT300_TOOL_SIDE_FRACTION
    m_base = FT300_MASS_KG - m_tool
    h_base = FT300_HEIGHT_M * 0.66
    h_tool = FT300_HEIGHT_M - h_base
    s = []
    s.append(
        f'{ind}<geom name="ft300_body" class="hand_visual" type="cylinder" size="{_v(FT300_RADIUS_M, h_base / 2)}" '
        f'pos="0 0 {h_base / 2:g}" mass="{m_base:g}" rgba="0.15 0.15 0.17 1"/>\n'
    )
    s.append(f'{ind}<body name="ft300_tool" pos="0 0 {FT300_ORIGIN_Z_M:g}">\n')
    i2 = ind + "    "
    s.append(f'{i2}<site name="ft300" size="0.006" rgba="0 1 0 1"/>\n')
    s.append(
        f'{i2}<geom name="ft300_plate" class="hand_visual" type="cylinder" size="{_v(FT300_RADIUS_M, h_tool / 2)}" '
        f'pos="0 0 {-h_tool / 2:g}" mass="{m_tool:g}" rgba="0.25 0.25 0.28 1"/>\n'
    )
    s.append(f'{i2}<body name="rh56" pos="0 0 0">\n')
    s.append(_hand_xml(i2 + "    "))
    s.append(f"{i2}</body>\n")
    s.append(f"{ind}</body>\n")
    return "".join(s)


def _hand_xml(ind: str) -> str:
    px, py, pz = PALM_HALF_M
    palm_c = PALM_BASE_Z_M + pz
    s = [
        f'{ind}<geom name="wrist_adapter" class="hand_visual" type="cylinder" size="{_v(0.03, PALM_BASE_Z_M / 2)}" '
        f'pos="0 0 {PALM_BASE_Z_M / 2:g}" mass="0.04" rgba="0.3 0.3 0.3 1"/>\n',
        f'{ind}<geom name="palm" class="hand" type="box" size="{_v(px, py, pz)}" pos="0 0 {palm_c:g}" '
        f'mass="{HAND_MASS_KG["palm"]:g}" rgba="0.9 0.9 0.92 1"/>\n',
        # the palm's own contact face, for the palm-contact lever-arm check
        f'{ind}<site name="palm_centre" pos="0 {-py:g} {palm_c:g}" size="0.004"/>\n',
    ]
    top = PALM_BASE_Z_M + 2 * pz
    r = FINGER_RADIUS_M
    for f in FINGERS:
        l1, l2 = FINGER_LEN_M[f]
        x = FINGER_X_M[f]
        pad = _v(0, -PAD_OFFSET_M, l2 - r - PAD_OFFSET_M)
        s.append(
            f'{ind}<body name="{f}_prox" pos="{_v(x, -0.004, top)}">\n'
            f'{ind}    <joint name="{f}_mcp" class="finger" range="{-RANGE_MARGIN_RAD:g} {FINGER_PROX_MAX_RAD + RANGE_MARGIN_RAD:g}"/>\n'
            f'{ind}    <geom name="{f}_prox_g" class="hand" type="capsule" size="{r:g}" fromto="0 0 0.004 0 0 {l1:g}" '
            f'mass="{HAND_MASS_KG["finger_prox"]:g}"/>\n'
            f'{ind}    <body name="{f}_dist" pos="0 0 {l1:g}">\n'
            f'{ind}        <joint name="{f}_pip" class="finger" range="{-RANGE_MARGIN_RAD:g} {(FINGER_PROX_MAX_RAD + RANGE_MARGIN_RAD) * FINGER_COUPLING:g}"/>\n'
            f'{ind}        <geom name="{f}_dist_g" class="hand" type="capsule" size="{r * 0.93:g}" '
            f'fromto="0 0 0.004 0 0 {l2 - r:g}" mass="{HAND_MASS_KG["finger_dist"]:g}"/>\n'
            f'{ind}        <geom name="{f}_pad" class="pad" type="sphere" size="{PAD_RADIUS_M:g}" pos="{pad}"/>\n'
            f'{ind}        <site name="{f}_pad" type="sphere" size="{PAD_RADIUS_M + 0.003:g}" pos="{pad}" rgba="1 0.5 0 0.3"/>\n'
            f'{ind}        <site name="{f}_tip" pos="{pad}" size="0.002"/>\n'
            f"{ind}    </body>\n"
            f"{ind}</body>\n"
        )
    # Thumb: a rotation joint about the palm's z, then bend (MCP) and IP joints coupled 1:1.
    tpad = _v(-PAD_OFFSET_M, 0, 0.018)
    s.append(
        f'{ind}<body name="thumb_base" pos="{_v(px - 0.006, -py - 0.004, PALM_BASE_Z_M + 0.030)}">\n'
        f'{ind}    <joint name="thumb_rot" class="finger" axis="0 0 -1" range="{-RANGE_MARGIN_RAD:g} {THUMB_ROT_MAX_RAD + RANGE_MARGIN_RAD:g}"/>\n'
        f'{ind}    <geom name="thumb_base_g" class="hand" type="capsule" size="0.009" fromto="0 0 0 0.022 0 0.012" '
        f'mass="{HAND_MASS_KG["thumb_base"]:g}"/>\n'
        f'{ind}    <body name="thumb_prox" pos="0.022 0 0.012" euler="0 0.9 0">\n'
        f'{ind}        <joint name="thumb_mcp" class="finger" axis="0 -1 0" range="{-RANGE_MARGIN_RAD:g} {THUMB_BEND_MAX_RAD + RANGE_MARGIN_RAD:g}"/>\n'
        f'{ind}        <geom name="thumb_prox_g" class="hand" type="capsule" size="0.0085" fromto="0 0 0 0 0 0.036" '
        f'mass="{HAND_MASS_KG["thumb_prox"]:g}"/>\n'
        f'{ind}        <body name="thumb_dist" pos="0 0 0.036">\n'
        f'{ind}            <joint name="thumb_ip" class="finger" axis="0 -1 0" range="{-RANGE_MARGIN_RAD:g} {(THUMB_BEND_MAX_RAD + RANGE_MARGIN_RAD) * THUMB_BEND_COUPLING:g}"/>\n'
        f'{ind}            <geom name="thumb_dist_g" class="hand" type="capsule" size="0.008" fromto="0 0 0.002 0 0 0.022" '
        f'mass="{HAND_MASS_KG["finger_dist"]:g}"/>\n'
        f'{ind}            <geom name="thumb_pad" class="pad" type="sphere" size="{PAD_RADIUS_M:g}" pos="{tpad}"/>\n'
        f'{ind}            <site name="thumb_pad" type="sphere" size="{PAD_RADIUS_M + 0.003:g}" pos="{tpad}" rgba="1 0.5 0 0.3"/>\n'
        f'{ind}            <site name="thumb_tip" pos="{tpad}" size="0.002"/>\n'
        f"{ind}        </body>\n"
        f"{ind}    </body>\n"
        f"{ind}</body>\n"
    )
    return "".join(s)


PAD_NAMES = ("little", "ring", "middle", "index", "thumb")


def _equality_xml() -> str:
    rows = [
        f'<joint name="{f}_couple" joint1="{f}_pip" joint2="{f}_mcp" polycoef="0 {FINGER_COUPLING:g} 0 0 0" '
        f'solref="0.005 1"/>'
        for f in FINGERS
    ]
    rows.append(
        f'<joint name="thumb_couple" joint1="thumb_ip" joint2="thumb_mcp" polycoef="0 {THUMB_BEND_COUPLING:g} 0 0 0" '
        f'solref="0.005 1"/>'
    )
    return "\n    ".join(rows)


def _actuator_xml(g: ArmGains) -> str:
    rows = []
    for i in range(6):
        lim = g.torque_limit_nm[i]
        rows.append(
            f'<position name="ur_pos{i + 1}" joint="ur_q{i + 1}" kp="{g.kp[i]:g}" ctrlrange="-6.2832 6.2832" '
            f'forcerange="{-lim:g} {lim:g}"/>'
        )
    for i in range(6):
        lim = g.torque_limit_nm[i]
        rows.append(
            f'<velocity name="ur_vel{i + 1}" joint="ur_q{i + 1}" kv="{g.kv[i]:g}" ctrlrange="-3.2 3.2" '
            f'forcerange="{-lim:g} {lim:g}"/>'
        )
    hand = {
        "little": ("little_mcp", FINGER_PROX_MAX_RAD),
        "ring": ("ring_mcp", FINGER_PROX_MAX_RAD),
        "middle": ("middle_mcp", FINGER_PROX_MAX_RAD),
        "index": ("index_mcp", FINGER_PROX_MAX_RAD),
        "thumb_bend": ("thumb_mcp", THUMB_BEND_MAX_RAD),
        "thumb_rot": ("thumb_rot", THUMB_ROT_MAX_RAD),
    }
    for name in RH56_DOF_NAMES:
        joint, qmax = hand[name]
        rows.append(
            f'<position name="rh56_{name}" joint="{joint}" kp="{FINGER_KP:g}" ctrlrange="0 {qmax:g}" '
            f'forcerange="{-FINGER_FORCE_LIMIT_NM:g} {FINGER_FORCE_LIMIT_NM:g}"/>'
        )
    return "\n    ".join(rows)


def _sensor_xml() -> str:
    rows = ['<force name="ft300_force" site="ft300"/>', '<torque name="ft300_torque" site="ft300"/>']
    rows += [f'<touch name="{p}_pad" site="{p}_pad"/>' for p in PAD_NAMES]
    return "\n    ".join(rows)


def build_mjcf(config: WorldConfig) -> str:
    """The whole world as one MJCF string (scene chosen by config.task)."""
    from glovity.world import scenes

    config.validate()
    g = config.gains
    scene = scenes.scene_xml(config)
    return f"""<mujoco model="glovity-{config.task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep_s:g}" integrator="implicitfast" cone="elliptic" noslip_iterations="0"/>
  <size memory="16M"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="2048"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="0.8 0.01 0.001"/>
    <default class="arm">
      <joint type="hinge" axis="0 0 1" damping="2" limited="true" range="{-UR5E_JOINT_LIMIT_RAD:g} {UR5E_JOINT_LIMIT_RAD:g}"/>
      <geom contype="2" conaffinity="9" group="1" mass="0"/>
    </default>
    <default class="hand">
      <geom contype="4" conaffinity="9" group="1" friction="1.0 0.01 0.001" rgba="0.88 0.88 0.9 1"/>
    </default>
    <default class="pad">
      <geom contype="4" conaffinity="9" group="1" mass="0.002" friction="1.2 0.01 0.001" rgba="0.95 0.55 0.2 1"/>
    </default>
    <default class="hand_visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
    <default class="finger">
      <joint type="hinge" axis="-1 0 0" damping="{FINGER_DAMPING:g}" armature="{FINGER_ARMATURE:g}"/>
    </default>
    <default class="env">
      <geom contype="1" conaffinity="14" group="0"/>
    </default>
    <default class="object">
      <geom contype="8" conaffinity="7" group="2"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.5 0.45" rgb2="0.5 0.45 0.4" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.8 0.85 0.9" rgb2="0.3 0.35 0.4" width="64" height="64"/>
  </asset>
  <worldbody>
    <light name="key" pos="-0.4 -0.8 1.6" dir="0.2 0.5 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <light name="fill" pos="0.4 0.6 1.4" dir="-0.3 -0.4 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <camera name="scene" pos="-0.45 -1.15 0.75" xyaxes="1 0 0 0 0.5 0.866" fovy="55"/>
    <camera name="top" pos="-0.45 -0.13 1.4" xyaxes="1 0 0 0 1 0" fovy="50"/>
    <geom name="table" class="env" type="box" size="0.8 0.7 0.02" pos="-0.35 -0.1 -0.02" material="table" friction="0.6 0.01 0.001"/>
    <body name="ur_base" pos="0 0 0">
      <geom name="ur_base_g" class="arm" type="cylinder" size="0.075 0.04" pos="0 0 0.04" rgba="0.35 0.55 0.75 1" contype="0" conaffinity="0"/>
{_arm_xml(g)}    </body>
{scene.bodies}
  </worldbody>
  <equality>
    {_equality_xml()}
    {scene.equality}
  </equality>
  <actuator>
    {_actuator_xml(g)}
  </actuator>
  <sensor>
    {_sensor_xml()}
  </sensor>
</mujoco>
"""
