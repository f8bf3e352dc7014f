"""Bought components the printed parts hold: dimensions in mm, each with its source.

Plain Python (no CAD import) so the manifest, the tests and the build script
share one set of figures. `confirmed=False` marks a figure that was not read
from a datasheet; it stays a parameter and the README lists it as UNCONFIRMED.
Measure your parts with calipers and edit the figure here before printing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class BoxComponent:
    """A rectangular body lying in its pocket: x, y in the pocket plane, z into the pocket."""

    name: str
    x_mm: float
    y_mm: float
    z_mm: float
    source: str
    confirmed: bool
    shape: str = "box"

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DiscComponent:
    """A round body lying flat in its pocket (axis into the pocket)."""

    name: str
    dia_mm: float
    thk_mm: float
    source: str
    confirmed: bool
    shape: str = "cylinder"

    def as_dict(self) -> dict:
        return asdict(self)


# XL330 lying on its 20 mm side: footprint D x H, height W. ROBOTIS gives W x H x D.
XL330 = BoxComponent(
    "XL330-M288-T",
    x_mm=26.0,
    y_mm=34.0,
    z_mm=20.0,
    source="ROBOTIS e-Manual XL330-M288-T specifications: 20.0 x 34.0 x 26.0 mm (W x H x D); "
    "horn axis assumed along D (UNCONFIRMED from the drawing)",
    confirmed=True,
)
# Servo horn disc that the horn pad seats on. No drawing at hand.
XL330_HORN = DiscComponent(
    "XL330 horn (supplied with the servo)",
    dia_mm=16.0,
    thk_mm=2.0,
    source="UNCONFIRMED: estimate, measure the horn supplied with your XL330",
    confirmed=False,
)
JY61P = BoxComponent(
    "WitMotion JY61P",
    x_mm=15.24,
    y_mm=15.24,
    z_mm=2.0,
    source="UNCONFIRMED: vendor listing figure 15.24 x 15.24 x 2 mm, no datasheet drawing checked",
    confirmed=False,
)
XIAO = BoxComponent(
    "Seeed XIAO ESP32S3",
    x_mm=21.0,
    y_mm=17.8,
    z_mm=3.5,
    source="Seeed Studio XIAO ESP32S3 wiki: 21 x 17.8 mm; 3.5 mm height with components is UNCONFIRMED (estimate)",
    confirmed=True,
)
L9110S = BoxComponent(
    "L9110S dual-channel module",
    x_mm=29.0,
    y_mm=23.0,
    z_mm=1.6,
    source="UNCONFIRMED: typical module PCB 29 x 23 mm (varies by seller), 1.6 mm FR-4; "
    "the pocket only locates the PCB",
    confirmed=False,
)
ERM = DiscComponent(
    "3 V coin ERM 0827",
    dia_mm=8.0,
    thk_mm=2.7,
    source="UNCONFIRMED: 0827 type designation = 8 mm dia x 2.7 mm, no datasheet",
    confirmed=False,
)
HALL_49E = BoxComponent(
    "49E Hall sensor (TO-92S, lying flat, branded face up)",
    x_mm=4.0,
    y_mm=3.0,
    z_mm=1.5,
    source="UNCONFIRMED: typical TO-92S body 4.0 x 3.0 x 1.5 mm; leads leave along -y",
    confirmed=False,
)
MAGNET = DiscComponent(
    "Neodymium disc magnet 5 x 2 mm",
    dia_mm=5.0,
    thk_mm=2.0,
    source="purchase specification in bom.csv (5 mm dia x 2 mm)",
    confirmed=True,
)
CONTACT_PAD_STEM = DiscComponent(
    "contact_pad stem (printed TPU, this design)",
    dia_mm=8.0,
    thk_mm=2.5,
    source="this design: hardware/cad/parts.py contact_pad()",
    confirmed=True,
)

ALL = {c.name: c for c in (XL330, XL330_HORN, JY61P, XIAO, L9110S, ERM, HALL_49E, MAGNET, CONTACT_PAD_STEM)}
