"""Parametric printed parts of the Glovity rig (build123d, algebra mode).

Every part function takes its parameters as keyword arguments with defaults
and returns (solid, pockets). A Pocket both cuts the solid and describes
itself for the manifest, so the geometry and the manifest cannot disagree:
the test suite (tests/host/test_hardware.py) reads the manifest and measures
each pocket in the exported STL by ray casting.

Frame and print orientation: z is up, z = 0 is the print bed; every part is
modelled in the orientation it is printed in. Units are mm.

This is a reference design ("Lego-style": a few parts, M2 screws, straps),
dimensioned from the component figures in components.py. It is not a copy of
the paper's CAD, which is not public.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from build123d import Box, Cylinder, Pos, Rot

import components as C

# Linear deflection used for the STL export. Round pockets are cut
# ROUND_ALLOWANCE_MM larger so the tessellated (inscribed) polygon still clears
# the component by the full clearance (OCC's deflection is approximate, hence 2x).
STL_TOLERANCE_MM = 0.01
ROUND_ALLOWANCE_MM = 2 * STL_TOLERANCE_MM
M2_CLEAR_MM = 2.2  # M2 clearance hole
M2_TAP_MM = 1.8  # M2 self-tapping into PLA


# ---------------------------------------------------------------- primitives


def bx(x0, x1, y0, y1, z0, z1):
    """Box from explicit extents."""
    return Pos((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2) * Box(x1 - x0, y1 - y0, z1 - z0)


def cz(cx, cy, z0, z1, r):
    """Cylinder along z."""
    return Pos(cx, cy, (z0 + z1) / 2) * Cylinder(r, z1 - z0)


def cyl_y(cx, czc, y0, y1, r):
    """Cylinder along y."""
    return Pos(cx, (y0 + y1) / 2, czc) * Rot(90, 0, 0) * Cylinder(r, y1 - y0)


# ---------------------------------------------------------------- pockets


@dataclass
class Pocket:
    """A blind pocket opening along +z (up=+1) or -z (up=-1) at `origin`.

    The component lies with its x along the part's x. `depth_mm` is measured
    from the opening plane to the floor. `exits` are wire or connector
    openings in the wall, as (angle_deg, half_width_deg) sectors in the
    pocket's u-v plane (u = +x, v = normal x u); the test does not probe the
    wall inside them. `floor_probe` offsets the depth probe (u, v) when the
    floor has a hole at the centre. `mouth_mm` extends the cut beyond the
    opening plane (through a curved or raised mouth).
    """

    name: str
    component: object
    clearance_mm: float
    origin: tuple[float, float, float]
    depth_mm: float
    up: int = 1
    recessed: bool = True
    exits: list[tuple[float, float]] = field(default_factory=list)
    floor_probe: tuple[float, float] = (0.0, 0.0)
    mouth_mm: float = 0.5

    def _z_range(self):
        z = self.origin[2]
        if self.up > 0:
            return z - self.depth_mm, z + self.mouth_mm
        return z - self.mouth_mm, z + self.depth_mm

    def cutter(self):
        x, y, _ = self.origin
        z0, z1 = self._z_range()
        c = self.component
        if c.shape == "box":
            hx = c.x_mm / 2 + self.clearance_mm
            hy = c.y_mm / 2 + self.clearance_mm
            return bx(x - hx, x + hx, y - hy, y + hy, z0, z1)
        r = c.dia_mm / 2 + self.clearance_mm + ROUND_ALLOWANCE_MM
        return cz(x, y, z0, z1, r)

    def spec(self) -> dict:
        c = self.component
        comp_z = c.z_mm if c.shape == "box" else c.thk_mm
        if self.recessed and self.depth_mm < comp_z:
            raise ValueError(
                f"pocket {self.name}: depth {self.depth_mm} mm < component height {comp_z} mm "
                "but the pocket is marked recessed"
            )
        return {
            "name": self.name,
            "component": c.name,
            "shape": c.shape,
            "clearance_mm": self.clearance_mm,
            "origin_mm": [round(v, 4) for v in self.origin],
            "normal": [0.0, 0.0, float(self.up)],
            "u": [1.0, 0.0, 0.0],
            "depth_mm": self.depth_mm,
            "recessed": self.recessed,
            "exits_deg": [list(e) for e in self.exits],
            "floor_probe_uv_mm": list(self.floor_probe),
        }


def _cut(solid, pockets, extra=()):
    for p in pockets:
        solid = solid - p.cutter()
    for e in extra:
        solid = solid - e
    return solid


# ---------------------------------------------------------------- forearm device
#
# Geometry of host/src/glovity/paths/README.md ("Servo geometry"): four XL330
# on a cuff round the forearm (volar, radial, dorsal, ulnar), each turning a
# horn pad parallel to the skin so its contact pad slides the skin along
# (t +- z)/sqrt(2). So each servo stands horn-down (horn axis normal to the
# skin) in a servo_mount; the mounts screw onto two TPU cuff halves.
#
# Heights (assembly, z = 0 at the mount's feet, skin at -cuff thickness):
#   deck bottom = standoff; the horn pad arm swings below the deck between the
#   legs; its contact pad protrudes `preload` past the skin plane.


def servo_mount(
    clearance=0.25,
    wall=2.4,
    wall_h=12.0,
    standoff=4.5,
    deck=3.0,
    leg_w=3.0,
    leg_gap=15.5,
    foot_w=5.5,
    foot_h=2.5,
    horn_hole_dia=21.0,
    horn_offset_y=0.0,
    cable_notch_w=10.0,
    foot_hole_dy=12.0,
):
    """Mount for one XL330 standing horn-down (footprint W x H = 20 x 34, D = 26 vertical).

    The servo sits on the deck, the horn reaches through the deck hole, and
    the horn pad swings in the space under the deck between the two legs
    (|x| < leg_gap). Feet take one M2 screw each (through the TPU cuff).
    UNCONFIRMED: the horn position along H (`horn_offset_y`, assumed centred)
    and the cable connector side (notch in the +y end wall).
    """
    s = C.XL330
    hx, hy = s.x_mm / 2 + clearance, s.y_mm / 2 + clearance
    leg_out = leg_gap + leg_w
    top = standoff + deck
    y_out = hy + wall
    body = (
        bx(-leg_out, leg_out, -y_out, y_out, standoff, top)  # deck
        + bx(-hx - wall, hx + wall, -y_out, y_out, top, top + wall_h)
    )  # pocket walls
    for sx in (-1, 1):
        body = body + bx(
            min(sx * leg_gap, sx * leg_out), max(sx * leg_gap, sx * leg_out), -y_out, y_out, 0, standoff
        )  # leg
        body = body + bx(
            min(sx * leg_gap, sx * (leg_out + foot_w)),
            max(sx * leg_gap, sx * (leg_out + foot_w)),
            -y_out,
            y_out,
            0,
            foot_h,
        )
    pockets = [
        Pocket(
            "servo",
            s,
            clearance,
            (0.0, 0.0, top + wall_h),
            wall_h,
            recessed=False,
            exits=[(90.0, 20.0)],
            floor_probe=(0.0, hy - 2.0),
        )
    ]
    extra = [
        cz(0.0, horn_offset_y, standoff - 1, top + 0.01, horn_hole_dia / 2),
        bx(-cable_notch_w / 2, cable_notch_w / 2, hy - 0.1, y_out + 1, top, top + wall_h + 1),
    ]
    for sx in (-1, 1):
        for dy in (-foot_hole_dy, foot_hole_dy):
            extra.append(cz(sx * (leg_out + foot_w / 2), dy, -1, foot_h + 1, M2_TAP_MM / 2))
    return _cut(body, pockets, extra), pockets


def horn_pad(
    arm_thick=3.5,
    boss_h=3.7,
    boss_dia=19.0,
    arm_len=8.0,
    arm_w=10.0,
    end_dia=12.0,
    horn_clearance=0.15,
    horn_depth=2.2,
    horn_pcd=12.0,
    horn_screw_dia=M2_CLEAR_MM,
    socket_clearance=0.15,
    socket_depth=2.5,
):
    """Arm on the XL330 horn, swinging parallel to the skin; carries a TPU contact pad.

    Printed arm-plate down: the horn recess opens on the top of the boss, the
    contact-pad socket on the bed face. Reach from the horn axis is
    arm_len + end_dia / 2 (14 mm), inside servo_mount's leg gap. The horn
    screw pattern (4 x M2 on `horn_pcd`, centre hole) is UNCONFIRMED.
    """
    top = arm_thick + boss_h
    body = (
        cz(0, 0, 0, top, boss_dia / 2)
        + bx(0, arm_len, -arm_w / 2, arm_w / 2, 0, arm_thick)
        + cz(arm_len, 0, 0, arm_thick, end_dia / 2)
    )
    pockets = [
        Pocket(
            "horn", C.XL330_HORN, horn_clearance, (0.0, 0.0, top), horn_depth, floor_probe=(horn_pcd / 2 - 3.0, 0.0)
        ),
        Pocket("pad_socket", C.CONTACT_PAD_STEM, socket_clearance, (arm_len, 0.0, 0.0), socket_depth, up=-1),
    ]
    extra = [cz(0, 0, -1, top + 1, 1.3)]
    for k in range(4):
        a = math.radians(45 + 90 * k)
        extra.append(cz(horn_pcd / 2 * math.cos(a), horn_pcd / 2 * math.sin(a), -1, top + 1, horn_screw_dia / 2))
    return _cut(body, pockets, extra), pockets


def contact_pad(dia=12.0, thick=3.0):
    """Soft TPU pad on the skin; its stem sits in the horn pad socket. `thick` sets the preload."""
    stem = C.CONTACT_PAD_STEM
    body = cz(0, 0, 0, thick, dia / 2) + cz(0, 0, thick, thick + stem.thk_mm, stem.dia_mm / 2)
    return body, []


def band(length, width, thick, hole_dia=0.0, holes_x=(), slot=None):
    """Flat TPU strap with optional holes (on the centre line) and an end slot."""
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, thick)
    extra = [cz(x, 0, -1, thick + 1, hole_dia / 2) for x in holes_x]
    if slot:
        x0, x1, w = slot
        extra.append(bx(x0, x1, -w / 2, w / 2, -1, thick + 1))
    return _cut(body, [], extra)


def cuff_half(
    length=120.0,
    width=44.0,
    thick=2.0,
    pitch=55.0,
    window_x=30.0,
    window_y=30.0,
    foot_hole_x=21.25,
    foot_hole_dy=12.0,
    slot_w=26.0,
    slot_t=4.0,
):
    """Half of the TPU forearm cuff carrying two servo mounts; two halves make the cuff.

    The halves are joined at both ends by 25 mm hook-and-loop straps through
    the end slots, so the cuff fits any forearm. `pitch` is the mount spacing
    (about a quarter of the forearm's circumference). The window under each
    mount lets the contact pad reach the skin.
    """
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, thick)
    extra = []
    for xc in (-pitch / 2, pitch / 2):
        extra.append(bx(xc - window_x / 2, xc + window_x / 2, -window_y / 2, window_y / 2, -1, thick + 1))
        for sx in (-1, 1):
            for dy in (-foot_hole_dy, foot_hole_dy):
                extra.append(cz(xc + sx * foot_hole_x, dy, -1, thick + 1, M2_CLEAR_MM / 2))
    for sx in (-1, 1):
        x_in = sx * (length / 2 - 3.0)
        extra.append(
            bx(min(x_in, x_in - sx * slot_t), max(x_in, x_in - sx * slot_t), -slot_w / 2, slot_w / 2, -1, thick + 1)
        )
    return _cut(body, [], extra), []


# ---------------------------------------------------------------- glove


def glove_carrier(
    length=78.0,
    width=62.0,
    base=3.0,
    xiao_clearance=0.2,
    xiao_depth=4.0,
    boss_wall=2.0,
    drv_clearance=0.2,
    drv_depth=1.8,
    usb_gap=13.0,
):
    """Back-of-hand carrier: XIAO ESP32-S3 (USB-C toward the wrist, -x) and three L9110S."""
    xiao = C.XIAO
    xc, yc = -20.0, 16.0
    hx, hy = xiao.x_mm / 2 + xiao_clearance, xiao.y_mm / 2 + xiao_clearance
    top = base + xiao_depth
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, base)
    body = body + bx(xc - hx - boss_wall, xc + hx + boss_wall, yc - hy - boss_wall, yc + hy + boss_wall, 0, top)
    pockets = [Pocket("xiao", xiao, xiao_clearance, (xc, yc, top), xiao_depth, exits=[(180.0, 45.0)])]
    for i, (dx, dy) in enumerate([(17.5, 15.5), (17.5, -15.5), (-18.5, -15.5)]):
        pockets.append(Pocket(f"l9110s_{i + 1}", C.L9110S, drv_clearance, (dx, dy, base), drv_depth))
    extra = [bx(xc - hx - boss_wall - 1, xc - hx + 0.1, yc - usb_gap / 2, yc + usb_gap / 2, base, top + 1)]
    for sx in (-1, 1):  # wrist/hand strap slots (20 mm strap)
        extra.append(bx(sx * (length / 2 - 3.5) - 1.0, sx * (length / 2 - 3.5) + 1.0, -11, 11, -1, base + 1))
    for y in (-24.0, -10.0):  # palm linkage screws
        extra.append(cz(-0.5, y, -1, base + 1, M2_CLEAR_MM / 2))
    return _cut(body, pockets, extra), pockets


def hand_imu_cradle(length=30.0, width=24.0, thick=4.5, clearance=0.2, depth=2.5, exit_w=6.0):
    """JY61P cradle on the back of the hand, threaded on the hand strap."""
    imu = C.JY61P
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, thick)
    pockets = [Pocket("imu_hand", imu, clearance, (0.0, 0.0, thick), depth, exits=[(270.0, 25.0)])]
    extra = [bx(-exit_w / 2, exit_w / 2, -width / 2 - 1, -imu.y_mm / 2, thick - depth, thick + 1)]
    for sx in (-1, 1):
        extra.append(bx(sx * 11.25 - 1.25, sx * 11.25 + 1.25, -9, 9, -1, thick + 1))
    return _cut(body, pockets, extra), pockets


def fingertip_cap(
    finger_dia=18.0,
    fit=0.5,
    wall=2.4,
    length=22.0,
    end_wall=2.0,
    z_axis=7.0,
    imu_clearance=0.2,
    imu_depth=2.4,
    erm_clearance=0.2,
    erm_depth=2.9,
    between=0.8,
    exit_w=5.0,
):
    """Cap on the back of a fingertip: JY61P on top, ERM pressing the nail from inside.

    The finger lies in a U channel along +y (closed at the tip end, open
    toward the bed); a TPU finger strap passes through the slots in the legs.
    Scale `finger_dia` per finger (the thumb usually needs ~20 mm).
    """
    r = finger_dia / 2 + fit
    arch_top = z_axis + r
    erm_top = arch_top + erm_depth
    imu_floor = erm_top + between
    top = imu_floor + imu_depth
    hx = r + wall
    y0, y1 = -length / 2, length / 2
    body = bx(-hx, hx, y0, y1, 0, top)
    channel = cyl_y(0, z_axis, y0 - 1, y1 - end_wall, r) + bx(-r, r, y0 - 1, y1 - end_wall, -1, z_axis)
    imu = C.JY61P
    pockets = [
        Pocket("imu", imu, imu_clearance, (0.0, 0.0, top), imu_depth, exits=[(270.0, 25.0)]),
        Pocket("erm", C.ERM, erm_clearance, (0.0, 0.0, arch_top), erm_depth, up=-1, mouth_mm=2.0),
    ]
    extra = [
        channel,
        bx(-exit_w / 2, exit_w / 2, y0 - 1, -imu.y_mm / 2, imu_floor, top + 1),  # IMU wires out the back
        cz(2.8, 0.0, erm_top - 0.1, imu_floor + 0.1, 0.8),  # ERM leads up to the IMU
        bx(-hx - 1, hx + 1, -4, 4, 1.5, 3.5),
    ]  # finger strap slots
    return _cut(body, pockets, extra), pockets


def thumb_pad(length=20.0, width=16.0, thick=5.0, clearance=0.15, depth=1.7, lead_w=3.6):
    """Pad on the thumb's index side with the 49E Hall sensor (branded face up, toward the magnet)."""
    hall = C.HALL_49E
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, thick)
    pockets = [Pocket("hall", hall, clearance, (0.0, 0.0, thick), depth, exits=[(270.0, 45.0)])]
    extra = [bx(-lead_w / 2, lead_w / 2, -width / 2 - 1, -hall.y_mm / 2, thick - depth, thick + 1)]
    for sx in (-1, 1):
        extra.append(bx(sx * 7.25 - 1.25, sx * 7.25 + 1.25, -6, 6, -1, thick + 1))
    return _cut(body, pockets, extra), pockets


def index_magnet_pad(length=16.0, width=14.0, thick=4.5, clearance=0.1, depth=2.1):
    """Pad on the index fingertip's thumb side holding the 5 x 2 mm magnet (glue it in)."""
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, thick)
    pockets = [Pocket("magnet", C.MAGNET, clearance, (0.0, 0.0, thick), depth)]
    extra = [bx(sx * 5.8 - 1.0, sx * 5.8 + 1.0, -5, 5, -1, thick + 1) for sx in (-1, 1)]
    return _cut(body, pockets, extra), pockets


def palm_linkage(length=150.0, width=16.0, thick=2.0, pad_len=40.0, pad_w=30.0, hole_pitch=14.0):
    """TPU linkage from the carrier round the hand edge to a palm pad and back."""
    body = bx(-length / 2, length / 2, -width / 2, width / 2, 0, thick) + bx(
        -pad_len / 2, pad_len / 2, -pad_w / 2, pad_w / 2, 0, thick
    )
    xs = [-length / 2 + 5, -length / 2 + 5 + hole_pitch, length / 2 - 5, length / 2 - 5 - hole_pitch]
    extra = [cz(x, 0, -1, thick + 1, M2_CLEAR_MM / 2) for x in xs]
    return _cut(body, [], extra), []


def finger_strap(length=80.0, width=7.0, thick=1.2, n_holes=6, pitch=5.0):
    """TPU finger strap through the leg slots of a cap or pad; pin or stitch it closed."""
    xs = [length / 2 - 4 - i * pitch for i in range(n_holes)] + [-length / 2 + 4]
    return band(length, width, thick, hole_dia=1.8, holes_x=xs), []


# ---------------------------------------------------------------- catalogue

PLA = "PLA"
TPU = "TPU"

# name -> (function, subsystem, material, qty, holds, print notes)
PARTS = {
    "servo_mount": (
        servo_mount,
        "forearm",
        PLA,
        4,
        "XL330-M288-T",
        "feet on the bed, pocket up; the deck bridges 31 mm between the legs, no supports",
    ),
    "horn_pad": (horn_pad, "forearm", PLA, 4, "XL330 horn; contact_pad", "arm plate on the bed, boss up; no supports"),
    "contact_pad": (contact_pad, "forearm", TPU, 4, "-", "disc on the bed, stem up"),
    "cuff_half": (cuff_half, "forearm", TPU, 2, "2x servo_mount", "flat"),
    "glove_carrier": (
        glove_carrier,
        "glove",
        PLA,
        1,
        "XIAO ESP32S3; 3x L9110S module",
        "flat, XIAO pocket up; no supports",
    ),
    "hand_imu_cradle": (hand_imu_cradle, "glove", PLA, 1, "JY61P (hand)", "flat, pocket up"),
    "fingertip_cap": (
        fingertip_cap,
        "glove",
        PLA,
        5,
        "JY61P; 3 V coin ERM",
        "channel opening on the bed; the 19 mm arch and the ERM pocket ceiling bridge without supports",
    ),
    "thumb_pad": (thumb_pad, "glove", PLA, 1, "49E Hall sensor", "flat, pocket up"),
    "index_magnet_pad": (index_magnet_pad, "glove", PLA, 1, "5 x 2 mm magnet", "flat, pocket up"),
    "palm_linkage": (palm_linkage, "glove", TPU, 1, "-", "flat"),
    "finger_strap": (finger_strap, "glove", TPU, 7, "-", "flat"),
}
