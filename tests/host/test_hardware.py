"""Hardware package: BOM totals, printed parts (manifold, pockets, bed), wiring drift.

Needs numpy only: the STLs are read by hardware/tools/meshcheck.py, not by a
CAD package, and the firmware config is parsed as a literal.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

REPO = Path(__file__).resolve().parents[2]
HW = REPO / "hardware"
MANIFEST = HW / "cad" / "manifest.json"
FIRMWARE_DEFAULTS = REPO / "firmware" / "glovefw" / "defaults.py"

# Tolerances against the paper's figures ($230 forearm, $70 glove, ~$300 total).
# Per subsystem +-25 %: the paper does not itemise its BOM and hobby-part prices
# vary that much between sellers. The total is held tighter, +-15 %.
SUBSYSTEM_TOLERANCE = 0.25
TOTAL_TOLERANCE = 0.15
BED_MM = (220.0, 220.0, 250.0)
MAX_STL_BYTES = 2_000_000
MAX_STL_TOTAL_BYTES = 10_000_000


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


mc = _load("hw_meshcheck", HW / "tools" / "meshcheck.py")
gw = _load("hw_gen_wiring", HW / "tools" / "gen_wiring.py")
bom = _load("hw_bom", HW / "tools" / "bom.py")
comps = _load("hw_components", HW / "cad" / "components.py")

manifest = json.loads(MANIFEST.read_text(encoding="utf-8"))
PARTS = {p["name"]: p for p in manifest["parts"]}
POCKETS = [(p["name"], pk["name"]) for p in manifest["parts"] for pk in p["pockets"]]
_mesh_cache: dict[str, np.ndarray] = {}


def mesh(part: str) -> np.ndarray:
    if part not in _mesh_cache:
        _mesh_cache[part] = mc.read_stl(HW / PARTS[part]["file"])
    return _mesh_cache[part]


# ---------------------------------------------------------------- BOM


def test_bom_totals_are_within_the_stated_tolerance_of_the_papers_figures(capsys):
    lines = bom.load()
    t = bom.totals(lines)
    with capsys.disabled():
        print(
            "\nBOM totals against the paper (tolerance +-%.0f%% per subsystem, +-%.0f%% total):\n%s"
            % (SUBSYSTEM_TOLERANCE * 100, TOTAL_TOLERANCE * 100, bom.report(lines))
        )
    for key in bom.SUBSYSTEMS:
        rel = (t[key] - bom.PAPER_USD[key]) / bom.PAPER_USD[key]
        assert abs(rel) <= SUBSYSTEM_TOLERANCE, f"{key}: ${t[key]:.2f} is {rel:+.0%} from ${bom.PAPER_USD[key]:.0f}"
    rel = (t["total"] - bom.PAPER_USD["total"]) / bom.PAPER_USD["total"]
    assert abs(rel) <= TOTAL_TOLERANCE, f"total ${t['total']:.2f} is {rel:+.0%} from $300"


REQUIRED = {
    "forearm": [
        ("XL330-M288-T", 4),
        ("U2D2", 1),
        ("Power Hub", 1),
        ("5 V", 1),
        ("Cable", 1),
        ("screw", 1),
        ("strap", 1),
    ],
    "glove": [
        ("XIAO ESP32S3", 1),
        ("JY61P", 6),
        ("49E", 1),
        ("magnet", 1),
        ("ERM", 5),
        ("L9110S", 3),
        ("prototype board", 1),
        ("wire", 1),
        ("strap", 1),
    ],
}


@pytest.mark.parametrize("subsystem", sorted(REQUIRED))
def test_bom_lists_every_part_the_issue_names_with_its_quantity(subsystem):
    lines = [ln for ln in bom.load() if ln.subsystem == subsystem]
    for word, qty in REQUIRED[subsystem]:
        found = [ln for ln in lines if word.lower() in f"{ln.item} {ln.spec}".lower()]
        assert found, f"{subsystem}: no BOM line mentions {word!r}"
        assert sum(ln.qty for ln in found) >= qty, f"{subsystem}: {word} qty {sum(ln.qty for ln in found)} < {qty}"


def test_bom_quantities_cover_the_firmware_config():
    cfg = gw.load_config(FIRMWARE_DEFAULTS)
    lines = bom.load()
    imus = sum(ln.qty for ln in lines if "JY61P" in ln.spec)
    drivers = sum(ln.qty for ln in lines if "L9110S" in ln.spec)
    erms = sum(ln.qty for ln in lines if "ERM" in ln.spec)
    n_erm_pins = sum(1 for k in cfg["pins"] if k.startswith("erm_"))
    assert imus == len(cfg["imus"])
    assert erms == n_erm_pins
    assert drivers * gw.L9110S_CHANNELS_PER_MODULE >= n_erm_pins


DENSITY_G_CM3 = {"PLA": 1.24, "TPU": 1.21}  # typical filament datasheet figures


@pytest.mark.parametrize("subsystem", ["forearm", "glove"])
@pytest.mark.parametrize("material", ["PLA", "TPU"])
def test_bom_filament_covers_the_parts_printed_solid(subsystem, material):
    need_g = sum(
        p["volume_mm3"] / 1000 * DENSITY_G_CM3[material] * p["qty"]
        for p in manifest["parts"]
        if p["subsystem"] == subsystem and p["material"] == material
    )
    have = [ln for ln in bom.load() if ln.subsystem == subsystem and ln.item == f"{material} filament"]
    assert len(have) == 1 and have[0].unit == "kg"
    assert have[0].qty * 1000 >= need_g, f"{subsystem} {material}: BOM {have[0].qty * 1000:.0f} g < {need_g:.0f} g"


def test_every_bom_price_is_dated_and_marked_for_recheck():
    for ln in bom.load():
        assert ln.price_date.year >= 2025, ln
        assert "re-check" in ln.notes.lower(), f"{ln.item}: notes must say the price is to be re-checked"


def test_bom_loader_names_the_bad_line_and_column(tmp_path):
    src = (HW / "bom.csv").read_text(encoding="utf-8").splitlines()
    bad = tmp_path / "bom.csv"
    bad.write_text("\n".join([src[0], src[1], src[2].replace(",32.10,", ",-1,")]) + "\n")
    with pytest.raises(bom.BomError, match="line 3: qty and unit_price_usd must be positive"):
        bom.load(bad)
    bad.write_text("\n".join([src[0], src[1].replace("forearm,", "arm,", 1)]) + "\n")
    with pytest.raises(bom.BomError, match="line 2: subsystem 'arm'"):
        bom.load(bad)


def test_readme_bom_table_is_generated_from_bom_csv():
    md = (HW / "README.md").read_text(encoding="utf-8")
    assert bom.extract(md) == bom.render(bom.load()), "run `python hardware/tools/bom.py`"


# ---------------------------------------------------------------- printed parts


def test_every_stl_is_in_the_manifest_and_every_part_has_an_stl():
    on_disk = {p.relative_to(HW).as_posix() for p in (HW / "stl").glob("*.stl")}
    assert on_disk == {p["file"] for p in manifest["parts"]}


@pytest.mark.parametrize("part", sorted(PARTS))
def test_stl_is_a_closed_consistently_oriented_two_manifold(part):
    rep = mc.check_mesh(mesh(part))
    assert rep.closed_manifold, f"{part}: {rep.problems}"
    assert rep.volume_mm3 > 0
    # A closed orientable surface has Euler characteristic 2 - 2 * genus (even, <= 2).
    assert rep.euler <= 2 and rep.euler % 2 == 0


@pytest.mark.parametrize("part", sorted(PARTS))
def test_stl_matches_its_manifest_entry(part):
    tris = mesh(part).reshape(-1, 3)
    bb = np.r_[tris.min(0), tris.max(0)]
    assert np.allclose(bb, PARTS[part]["bbox_mm"], atol=0.05), "STL and manifest disagree: run `make stl`"
    vol = mc.check_mesh(mesh(part)).volume_mm3
    assert vol == pytest.approx(PARTS[part]["volume_mm3"], rel=0.01)


@pytest.mark.parametrize("part", sorted(PARTS))
def test_part_fits_a_220_x_220_x_250_bed_and_sits_flat_on_it(part):
    tris = mesh(part)
    pts = tris.reshape(-1, 3)
    ext = pts.max(0) - pts.min(0)
    assert ext[0] <= BED_MM[0] and ext[1] <= BED_MM[1] and ext[2] <= BED_MM[2], f"{part}: {ext} mm"
    assert abs(pts[:, 2].min()) < 1e-4, f"{part}: lowest point z = {pts[:, 2].min()} mm, not on the bed"
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    on_bed = (np.abs(tris[:, :, 2]).max(1) < 1e-4) & (n[:, 2] < 0)
    contact_mm2 = 0.5 * np.linalg.norm(n[on_bed], axis=1).sum()
    assert contact_mm2 >= 50.0, f"{part}: only {contact_mm2:.0f} mm^2 touch the bed"


def test_stl_files_stay_small():
    sizes = {p.name: p.stat().st_size for p in (HW / "stl").glob("*.stl")}
    assert max(sizes.values()) < MAX_STL_BYTES, sizes
    assert sum(sizes.values()) < MAX_STL_TOTAL_BYTES


@pytest.mark.parametrize("part,pocket", POCKETS)
def test_pocket_clears_its_component_by_the_stated_clearance(part, pocket, capsys):
    spec = next(pk for pk in PARTS[part]["pockets"] if pk["name"] == pocket)
    comp = manifest["components"][spec["component"]]
    rep = mc.check_pocket(mesh(part), spec, comp)
    with capsys.disabled():
        print(
            f"\n  {part}/{pocket}: {comp['name']}, clearance stated {spec['clearance_mm']:.2f} mm, "
            f"measured {rep.min_clearance_mm:.3f}..{rep.max_clearance_mm:.3f} mm, depth {rep.depth_mm:.2f} mm",
            end="",
        )
    assert not rep.problems, "\n".join(rep.problems)


def test_pocket_check_fails_when_a_real_pocket_wall_moves_in_by_0_1_mm():
    part = "hand_imu_cradle"
    spec = PARTS[part]["pockets"][0]
    comp = manifest["components"][spec["component"]]
    tris = mesh(part).copy()
    wall_y = spec["origin_mm"][1] + comp["y_mm"] / 2 + spec["clearance_mm"]
    on_wall = np.abs(tris[:, :, 1] - wall_y) < 1e-4
    assert on_wall.any(), "the +y pocket wall was not found in the STL"
    tris[:, :, 1] = np.where(on_wall, tris[:, :, 1] - 0.1, tris[:, :, 1])
    assert mc.check_pocket(mesh(part), spec, comp).problems == []
    assert any("needs" in p for p in mc.check_pocket(tris, spec, comp).problems)


def test_stls_and_manifest_were_built_from_the_current_cad_sources():
    # Same digest as hardware/cad/build.py's source_digest(), recomputed here without build123d.
    import hashlib

    h = hashlib.sha256()
    for name in ("components.py", "parts.py", "build.py"):
        data = (HW / "cad" / name).read_bytes().replace(b"\r\n", b"\n")
        h.update(name.encode() + b"\0" + data + b"\0")
    assert manifest["source_sha256"] == h.hexdigest(), (
        "hardware/cad changed since the STLs were generated: run `make stl` and commit hardware/stl"
    )


def test_manifest_components_are_the_ones_in_components_py():
    assert manifest["components"] == {k: c.as_dict() for k, c in comps.ALL.items()}


def test_every_part_states_material_quantity_and_print_settings():
    profiles = manifest["print_profiles"]
    for p in manifest["parts"]:
        assert p["material"] in ("PLA", "TPU"), p["name"]
        assert isinstance(p["qty"], int) and p["qty"] >= 1, p["name"]
        prof = profiles[p["print"]["profile"]]
        assert prof["layer_height_mm"] > 0 and prof["infill_percent"] > 0 and p["print"]["orientation"]
        for pk in p["pockets"]:
            assert pk["clearance_mm"] > 0 and pk["component"] in manifest["components"]
    # The paper: PLA for rigid parts, TPU for straps and the palm linkage.
    assert all(PARTS[n]["material"] == "TPU" for n in PARTS if "strap" in n or "cuff" in n)
    assert PARTS["palm_linkage"]["material"] == "TPU"
    assert sum(p["qty"] for p in manifest["parts"] if p["holds"] == "XL330-M288-T") == 4


def test_horn_pad_swings_clear_of_the_servo_mount_legs_and_feet_match_the_cuff():
    mount, pad, cuff = (PARTS[n]["parameters"] for n in ("servo_mount", "horn_pad", "cuff_half"))
    reach = pad["arm_len"] + pad["end_dia"] / 2
    assert max(reach, pad["boss_dia"] / 2) < mount["leg_gap"]
    assert pad["boss_dia"] < mount["horn_hole_dia"]
    assert cuff["foot_hole_x"] == pytest.approx(mount["leg_gap"] + mount["leg_w"] + mount["foot_w"] / 2)
    assert cuff["foot_hole_dy"] == mount["foot_hole_dy"]
    # The pad reaches through the cuff window at every swing angle up to 90 deg.
    assert reach < min(cuff["window_x"], cuff["window_y"]) / 2


# ---------------------------------------------------------------- the STL checker itself


def _quad(axis, sign, c, a0, a1, b0, b1):
    """Two triangles of an axis-aligned rectangle, normal along sign * axis."""
    a_ax, b_ax = (axis + 1) % 3, (axis + 2) % 3

    def p(a, b):
        v = [0.0, 0.0, 0.0]
        v[axis], v[a_ax], v[b_ax] = c, a, b
        return v

    t = [[p(a0, b0), p(a1, b0), p(a1, b1)], [p(a0, b0), p(a1, b1), p(a0, b1)]]
    return t if sign > 0 else [tri[::-1] for tri in t]


def block_mesh(grid, filled):
    """Closed mesh of the filled cells of a rectilinear grid (faces between filled and empty)."""
    tris = []
    shape = filled.shape
    for idx in zip(*np.nonzero(filled)):
        for axis in range(3):
            for sign in (-1, 1):
                nb = list(idx)
                nb[axis] += sign
                if 0 <= nb[axis] < shape[axis] and filled[tuple(nb)]:
                    continue
                c = grid[axis][idx[axis] + (sign > 0)]
                a_ax, b_ax = (axis + 1) % 3, (axis + 2) % 3
                tris += _quad(
                    axis,
                    sign,
                    c,
                    grid[a_ax][idx[a_ax]],
                    grid[a_ax][idx[a_ax] + 1],
                    grid[b_ax][idx[b_ax]],
                    grid[b_ax][idx[b_ax] + 1],
                )
    return np.asarray(tris, dtype=np.float64)


def pocket_block(px, py, depth, wall=2.0, floor=1.5):
    """A block with one open rectangular pocket px x py x depth at its top centre."""
    xs = [0.0, wall, wall + px, 2 * wall + px]
    ys = [0.0, wall, wall + py, 2 * wall + py]
    zs = [0.0, floor, floor + depth]
    filled = np.ones((3, 3, 2), dtype=bool)
    filled[1, 1, 1] = False
    spec = {
        "name": "p",
        "origin_mm": [wall + px / 2, wall + py / 2, floor + depth],
        "normal": [0, 0, 1],
        "u": [1, 0, 0],
        "depth_mm": depth,
        "recessed": False,
        "exits_deg": [],
    }
    return block_mesh((xs, ys, zs), filled), spec


def test_checker_accepts_a_closed_block_and_reads_back_binary_and_ascii(tmp_path):
    tris, _ = pocket_block(10.0, 6.0, 3.0)
    rep = mc.check_mesh(tris)
    assert rep.closed_manifold, rep.problems
    assert rep.volume_mm3 == pytest.approx(14 * 10 * 4.5 - 10 * 6 * 3)
    for ascii_ in (False, True):
        f = tmp_path / f"b{int(ascii_)}.stl"
        mc.write_stl(f, tris, ascii=ascii_)
        back = mc.read_stl(f)
        assert back.shape == tris.shape and np.allclose(back, tris, atol=1e-5)
        assert mc.check_mesh(back).closed_manifold


def test_checker_reports_a_hole_a_flipped_triangle_and_inside_out_normals():
    tris, _ = pocket_block(10.0, 6.0, 3.0)
    holed = mc.check_mesh(tris[1:])
    assert holed.boundary_edges > 0 and not holed.closed_manifold
    flipped = tris.copy()
    flipped[5] = flipped[5][::-1]
    assert mc.check_mesh(flipped).misoriented_edges > 0
    inside_out = mc.check_mesh(tris[:, ::-1])
    assert inside_out.volume_mm3 < 0 and not inside_out.closed_manifold


def test_checker_rejects_two_blocks_touching_along_an_edge():
    filled = np.zeros((2, 2, 1), dtype=bool)
    filled[0, 0, 0] = filled[1, 1, 0] = True
    tris = block_mesh(([0, 1, 2], [0, 1, 2], [0, 1]), filled)
    rep = mc.check_mesh(tris)
    assert rep.nonmanifold_edges > 0 and not rep.closed_manifold


def test_reader_rejects_a_truncated_binary_stl(tmp_path):
    tris, _ = pocket_block(10.0, 6.0, 3.0)
    f = tmp_path / "t.stl"
    mc.write_stl(f, tris)
    f.write_bytes(f.read_bytes()[:-7])
    with pytest.raises(mc.StlError, match="t.stl"):
        mc.read_stl(f)


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(2.0, 30.0),
    cy=st.floats(2.0, 30.0),
    cz=st.floats(0.5, 5.0),
    clearance=st.floats(0.05, 0.5),
    error=st.floats(-0.3, 0.3),
)
def test_pocket_checker_passes_exact_pockets_and_fails_shrunk_or_loose_ones(cx, cy, cz, clearance, error):
    comp = {"shape": "box", "x_mm": cx, "y_mm": cy, "z_mm": cz}
    tris, spec = pocket_block(cx + 2 * (clearance + error), cy + 2 * clearance, cz + 0.3)
    spec["clearance_mm"] = clearance
    rep = mc.check_pocket(tris, spec, comp, slack_mm=0.05)
    if abs(error) < 1e-3:
        assert rep.problems == [], rep.problems
        assert rep.min_clearance_mm == pytest.approx(clearance, abs=1e-3)
    elif error < -1e-3:
        assert any("needs" in p for p in rep.problems)
    elif error > 0.05 + 1e-3:
        assert any("looser" in p for p in rep.problems)
    else:  # looser than stated but within the slack: accepted
        assert not any("needs" in p for p in rep.problems)


def test_pocket_checker_reports_a_covered_mouth_and_a_wrong_depth():
    tris, spec = pocket_block(10.0, 6.0, 3.0)
    comp = {"shape": "box", "x_mm": 9.6, "y_mm": 5.6, "z_mm": 2.0}
    spec["clearance_mm"] = 0.2
    lid = np.asarray(_quad(2, 1, 6.0, 0, 14, 0, 10) + _quad(2, -1, 5.0, 0, 14, 0, 10))
    assert any("mouth" in p for p in mc.check_pocket(np.r_[tris, lid], spec, comp).problems)
    spec["depth_mm"] = 3.5
    assert any("floor" in p for p in mc.check_pocket(tris, spec, comp).problems)


# ---------------------------------------------------------------- wiring


def test_wiring_md_tables_equal_what_gen_wiring_generates_from_the_firmware_config():
    md = (HW / "wiring.md").read_text(encoding="utf-8")
    assert gw.extract(md) == gw.render(gw.load_config(FIRMWARE_DEFAULTS)), (
        "hardware/wiring.md is stale: run `make wiring`"
    )


def test_wiring_pin_table_lists_every_pin_of_the_config():
    cfg = gw.load_config(FIRMWARE_DEFAULTS)
    block = gw.render(cfg)
    for name, pin in cfg["pins"].items():
        assert f"| {name} | {pin['pad']} | {pin['gpio']} |" in block
    for imu in cfg["imus"]:
        assert f"| {imu['name']} | {imu['bus']} | 0x{imu['addr']:02X} |" in block


def _copy_config(tmp_path, edit):
    text = FIRMWARE_DEFAULTS.read_text(encoding="utf-8")
    new = edit(text)
    assert new != text, "the edit did not apply"
    p = tmp_path / "defaults.py"
    p.write_text(new, encoding="utf-8")
    return p


def test_gen_wiring_check_fails_on_drift_and_regenerates(tmp_path, capsys):
    cfg = _copy_config(
        tmp_path, lambda t: t.replace('"erm_ring": {"gpio": 7, "pad": "D8"}', '"erm_ring": {"gpio": 9, "pad": "D10"}')
    )
    wiring = tmp_path / "wiring.md"
    shutil.copy(HW / "wiring.md", wiring)
    assert gw.main(["--config", str(cfg), "--wiring", str(wiring), "--check"]) == 1
    assert "D10" in capsys.readouterr().out
    assert gw.main(["--config", str(cfg), "--wiring", str(wiring)]) == 0
    assert gw.main(["--config", str(cfg), "--wiring", str(wiring), "--check"]) == 0
    assert "| erm_ring | D10 | 9 |" in wiring.read_text()
    assert wiring.read_text().startswith("# Wiring")  # hand-written text is kept


@pytest.mark.parametrize(
    "old,new,message",
    [
        ('"hall": {"gpio": 1, "pad": "D0/A0"}', '"hall": {"gpio": 2, "pad": "D0/A0"}', "pad D0 is GPIO1"),
        ('"erm_ring": {"gpio": 7, "pad": "D8"}', '"erm_ring": {"gpio": 8, "pad": "D9"}', "already used"),
        ('{"name": "ring", "bus": 0, "addr": 0x54}', '{"name": "ring", "bus": 0, "addr": 0x50}', "0x50 already used"),
        ('{"name": "ring", "bus": 0, "addr": 0x54}', '{"name": "ring", "bus": 2, "addr": 0x54}', "must be 0 or 1"),
        ('"erm_little": {"gpio": 8, "pad": "D9"},', "", "pins.erm_little is missing"),
    ],
)
def test_gen_wiring_rejects_a_config_that_cannot_be_wired(tmp_path, old, new, message):
    cfg = gw.load_config(_copy_config(tmp_path, lambda t: t.replace(old, new)))
    with pytest.raises(gw.WiringError, match=message):
        gw.render(cfg)


def test_hall_may_move_to_another_adc1_pad(tmp_path):
    cfg = gw.load_config(
        _copy_config(
            tmp_path, lambda t: t.replace('"hall": {"gpio": 1, "pad": "D0/A0"}', '"hall": {"gpio": 9, "pad": "D10"}')
        )
    )
    assert "| hall | D10 | 9 | 49E Hall output (thumb pad) | ADC1 channel 8;" in gw.render(cfg)


def test_hall_on_a_pin_without_adc1_is_rejected(tmp_path):
    cfg = gw.load_config(
        _copy_config(
            tmp_path,
            lambda t: t.replace('"i2c1_sda": {"gpio": 43, "pad": "D6"},', "").replace(
                '"hall": {"gpio": 1, "pad": "D0/A0"}', '"hall": {"gpio": 43, "pad": "D6"}'
            ),
        )
    )
    with pytest.raises(gw.WiringError, match="not an ADC1 input"):
        gw.render(cfg)


def test_split_bus_option_puts_imus_on_the_bus_1_pads(tmp_path):
    cfg = gw.load_config(
        _copy_config(
            tmp_path,
            lambda t: t.replace(
                '{"name": "ring", "bus": 0, "addr": 0x54}', '{"name": "ring", "bus": 1, "addr": 0x50}'
            ).replace('{"name": "little", "bus": 0, "addr": 0x55}', '{"name": "little", "bus": 1, "addr": 0x51}'),
        )
    )
    block = gw.render(cfg)
    assert "| ring | 1 | 0x50 | D6 (GPIO43) | D7 (GPIO44) |" in block
    assert "SDA of the 2 JY61P on bus 1" in block and "SDA of the 4 JY61P on bus 0" in block


def test_power_budget_states_the_servo_stall_current_and_a_supply_with_margin():
    block = gw.render(gw.load_config(FIRMWARE_DEFAULTS))
    stall = gw.XL330_COUNT * gw.XL330_STALL_A
    assert f"| {stall:.2f} |" in block and "5.88" in block
    assert f"at least {stall * 1.2:.1f} A" in block
    supply = [ln for ln in bom.load() if ln.item == "Servo supply"][0]
    amps = float(supply.spec.split(" A ")[0].split()[-1])
    assert amps >= stall * (1 + gw.SUPPLY_MARGIN), "the BOM's servo supply is smaller than the budget asks"
