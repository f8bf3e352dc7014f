#!/usr/bin/env python3
"""Small STL toolkit on numpy alone: read (binary and ASCII), weld, check, ray-cast.

Used by tests/host/test_hardware.py so the printed-part checks need no CAD
package; also a command-line check of STL files:

    python hardware/tools/meshcheck.py hardware/stl/*.stl

A mesh passes as a closed 2-manifold when every edge is shared by exactly two
triangles, every vertex's triangle fan is a single disc, the triangles are
consistently oriented (each directed edge occurs once, its reverse once), no
triangle is degenerate, and the enclosed signed volume is positive (normals
point outward).
"""

from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class StlError(ValueError):
    """The file is not a readable STL; the message names the file."""


# ---------------------------------------------------------------- reading / writing


def read_stl(path: str | Path) -> np.ndarray:
    """Triangles of an STL file as an (n, 3, 3) float64 array (vertex coordinates)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) >= 84:
        (n,) = struct.unpack_from("<I", data, 80)
        if len(data) == 84 + 50 * n:
            rec = np.frombuffer(
                data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]), count=n, offset=84
            )
            return rec["v"].astype(np.float64)
    if data.lstrip()[:5].lower() == b"solid":
        return _read_ascii(path, data)
    raise StlError(
        f"{path}: neither a binary STL (size {len(data)} does not match its triangle "
        "count) nor an ASCII STL (no 'solid' header)"
    )


def _read_ascii(path: Path, data: bytes) -> np.ndarray:
    verts = []
    for lineno, line in enumerate(data.decode("ascii", errors="replace").splitlines(), start=1):
        tok = line.split()
        if tok and tok[0].lower() == "vertex":
            if len(tok) != 4:
                raise StlError(f"{path}:{lineno}: malformed vertex line")
            try:
                verts.append([float(t) for t in tok[1:]])
            except ValueError as exc:
                raise StlError(f"{path}:{lineno}: {exc}") from exc
    if len(verts) % 3:
        raise StlError(f"{path}: {len(verts)} vertices is not a whole number of triangles")
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3, 3)


def _normals(tris: np.ndarray) -> np.ndarray:
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def write_stl(path: str | Path, tris: np.ndarray, ascii: bool = False, name: str = "part") -> None:
    """Write triangles as a binary (default) or ASCII STL."""
    tris = np.asarray(tris, dtype=np.float64)
    nrm = _normals(tris)
    if ascii:
        out = [f"solid {name}"]
        for t, n in zip(tris, nrm):
            out.append(f"  facet normal {n[0]:.6e} {n[1]:.6e} {n[2]:.6e}\n    outer loop")
            out += [f"      vertex {v[0]:.6e} {v[1]:.6e} {v[2]:.6e}" for v in t]
            out.append("    endloop\n  endfacet")
        out.append(f"endsolid {name}\n")
        Path(path).write_text("\n".join(out), encoding="ascii")
        return
    rec = np.zeros(len(tris), dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]))
    rec["n"], rec["v"] = nrm, tris
    Path(path).write_bytes(b"\0" * 80 + struct.pack("<I", len(tris)) + rec.tobytes())


# ---------------------------------------------------------------- topology


def weld(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge identical vertex coordinates: (vertices (m, 3), faces (n, 3) int)."""
    verts, inv = np.unique(tris.reshape(-1, 3), axis=0, return_inverse=True)
    return verts, inv.reshape(-1, 3)


@dataclass
class MeshReport:
    triangles: int
    vertices: int
    edges: int
    boundary_edges: int  # used by one triangle
    nonmanifold_edges: int  # used by three or more
    misoriented_edges: int  # a directed edge used twice: neighbours disagree on orientation
    degenerate_triangles: int
    nonmanifold_vertices: int  # fan is not a single disc
    volume_mm3: float
    euler: int
    problems: list[str] = field(default_factory=list)

    @property
    def closed_manifold(self) -> bool:
        return not self.problems


def check_mesh(tris: np.ndarray, area_eps: float = 1e-12) -> MeshReport:
    verts, faces = weld(tris)
    n = len(faces)
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    area2 = np.linalg.norm(
        np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1
    )
    degenerate |= area2 <= area_eps
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    _, und_counts = np.unique(und, axis=0, return_counts=True)
    _, dir_counts = np.unique(directed, axis=0, return_counts=True)
    boundary = int(np.sum(und_counts == 1))
    nonmanifold = int(np.sum(und_counts > 2))
    misoriented = int(np.sum(dir_counts > 1))
    bad_vertices = _nonmanifold_vertices(faces, len(verts))
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    volume = float(np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0)
    euler = len(verts) - len(und_counts) + n
    rep = MeshReport(
        n,
        len(verts),
        len(und_counts),
        boundary,
        nonmanifold,
        misoriented,
        int(degenerate.sum()),
        bad_vertices,
        volume,
        euler,
    )
    for label, count in (
        ("boundary edges (holes)", boundary),
        ("edges shared by >2 triangles", nonmanifold),
        ("inconsistently oriented edges", misoriented),
        ("degenerate triangles", rep.degenerate_triangles),
        ("non-manifold vertices", bad_vertices),
    ):
        if count:
            rep.problems.append(f"{count} {label}")
    if n == 0:
        rep.problems.append("no triangles")
    elif volume <= 0:
        rep.problems.append(f"signed volume {volume:.3f} mm^3 is not positive (normals point inward)")
    return rep


def _nonmanifold_vertices(faces: np.ndarray, n_verts: int) -> int:
    """Count vertices whose link (the opposite edges of their triangles) is not one cycle."""
    a = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    b = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    centre = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    order = np.argsort(centre, kind="stable")
    centre, a, b = centre[order], a[order], b[order]
    starts = np.flatnonzero(np.r_[True, centre[1:] != centre[:-1]])
    ends = np.r_[starts[1:], len(centre)]
    bad = 0
    for s, e in zip(starts, ends):
        nxt = dict(zip(a[s:e].tolist(), b[s:e].tolist()))
        if len(nxt) != e - s:
            bad += 1
            continue
        cur, steps = a[s], 0
        start = cur
        while True:
            cur = nxt.get(cur)
            steps += 1
            if cur is None or cur == start or steps > e - s:
                break
        if cur != start or steps != e - s:
            bad += 1
    return bad


# ---------------------------------------------------------------- ray casting


def ray_distances(tris: np.ndarray, origin, direction, eps: float = 1e-9) -> np.ndarray:
    """Sorted distances along a unit ray to every triangle it crosses (Moller-Trumbore)."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    v0 = tris[:, 0]
    e1 = tris[:, 1] - v0
    e2 = tris[:, 2] - v0
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > eps
    inv = np.zeros_like(det)
    inv[ok] = 1.0 / det[ok]
    s = o - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    tol = 1e-9
    hit = ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t > tol)
    return np.sort(t[hit])


def nearest_hit(tris: np.ndarray, origin, direction) -> float:
    """Distance to the first surface along the ray, or inf if it escapes."""
    d = ray_distances(tris, origin, direction)
    return float(d[0]) if len(d) else math.inf


# ---------------------------------------------------------------- pockets


@dataclass
class PocketReport:
    name: str
    problems: list[str]
    min_clearance_mm: float  # smallest measured wall gap to the component, over all probes
    max_clearance_mm: float
    depth_mm: float


def _expected_wall(shape: str, half_x: float, half_y: float, radius: float, theta: float) -> float:
    if shape == "cylinder":
        return radius
    c, s = abs(math.cos(theta)), abs(math.sin(theta))
    cand = []
    if c > 1e-12:
        cand.append(half_x / c)
    if s > 1e-12:
        cand.append(half_y / s)
    return min(cand)


def check_pocket(
    tris: np.ndarray,
    pocket: dict,
    component: dict,
    slack_mm: float = 0.05,
    round_allowance_mm: float = 0.02,
    step_deg: float = 30.0,
    depth_fractions=(0.15, 0.5, 0.85),
) -> PocketReport:
    """Measure one pocket of a part by ray casting and compare it with its component.

    At several depths, rays from the pocket axis in every `step_deg` direction
    (except the wire exits) must meet a wall no closer than the component's
    outline grown by the stated clearance, and no farther than that plus
    `slack_mm` (+ `round_allowance_mm`, the extra cut that keeps a round
    pocket's tessellated polygon outside the clearance circle). The floor must be at the stated
    depth, and the mouth must be open.
    """
    name = pocket["name"]
    n = np.asarray(pocket["normal"], float)
    u = np.asarray(pocket["u"], float)
    v = np.cross(n, u)
    origin = np.asarray(pocket["origin_mm"], float)
    depth = float(pocket["depth_mm"])
    clr = float(pocket["clearance_mm"])
    shape = component["shape"]
    if shape == "box":
        cx, cy, cz = component["x_mm"] / 2, component["y_mm"] / 2, component["z_mm"]
        r_comp = 0.0
    else:
        cx = cy = r_comp = component["dia_mm"] / 2
        cz = component["thk_mm"]
    problems: list[str] = []
    gaps = []
    exits = [(math.radians(a), math.radians(w)) for a, w in pocket.get("exits_deg", [])]
    k_max = int(round(360.0 / step_deg))
    for frac in depth_fractions:
        p0 = origin - n * depth * frac
        for k in range(k_max):
            th = math.radians(k * step_deg)
            if any(abs((th - a + math.pi) % (2 * math.pi) - math.pi) <= w + 1e-9 for a, w in exits):
                continue
            d = math.cos(th) * u + math.sin(th) * v
            hit = nearest_hit(tris, p0, d)
            comp_edge = _expected_wall(shape, cx, cy, r_comp, th)
            want = _expected_wall(shape, cx + clr, cy + clr, r_comp + clr, th)
            where = f"{name}: at {frac:.0%} depth, {k * step_deg:.0f} deg"
            if math.isinf(hit):
                problems.append(f"{where}: no wall (ray escapes)")
                continue
            # Distance along the ray converts to the clearance normal to the wall.
            scale = want - comp_edge
            gap = (hit - comp_edge) / (want - comp_edge) * clr if scale > 0 else hit - comp_edge
            gaps.append(gap)
            upper = want + slack_mm + (round_allowance_mm if shape == "cylinder" else 0.0)
            if hit < want - 1e-4:
                problems.append(f"{where}: wall at {hit:.3f} mm, component + clearance needs {want:.3f} mm")
            elif hit > upper:
                problems.append(f"{where}: wall at {hit:.3f} mm, looser than {upper:.3f} mm")
    fu, fv = pocket.get("floor_probe_uv_mm", (0.0, 0.0))
    floor = nearest_hit(tris, origin + fu * u + fv * v + n * 1e-3, -n) - 1e-3
    if abs(floor - depth) > 0.02:
        problems.append(f"{name}: floor at {floor:.3f} mm, stated depth {depth:.3f} mm")
    if pocket.get("recessed") and floor < cz - 1e-4:
        problems.append(f"{name}: depth {floor:.3f} mm < component height {cz:.3f} mm (marked recessed)")
    mouth = nearest_hit(tris, origin - n * depth * 0.5, n)
    if not math.isinf(mouth):
        problems.append(f"{name}: mouth is covered {mouth - depth * 0.5:.3f} mm above the opening plane")
    return PocketReport(name, problems, min(gaps) if gaps else math.nan, max(gaps) if gaps else math.nan, floor)


def main(argv: list[str]) -> int:
    rc = 0
    for f in argv:
        try:
            rep = check_mesh(read_stl(f))
        except (StlError, OSError) as exc:
            print(f"{f}: {exc}")
            rc = 1
            continue
        status = "closed 2-manifold" if rep.closed_manifold else "; ".join(rep.problems)
        print(f"{f}: {rep.triangles} triangles, volume {rep.volume_mm3:.0f} mm^3: {status}")
        rc |= not rep.closed_manifold
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
