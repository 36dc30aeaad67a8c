"""Procedural objects built from parametric parts: chairs, tables, sofas, airplanes, cars.

Canonical frame: the ShapeNetCore **v1** model frame. ShapeNetCore v1 aligns models with up = +y and front =
+x (v2 re-aligned them to front = -z; the PC15k map v2 -> v1 ``(x, y, z) -> (-z, y, -x)`` sends v2's -z front
to +x). So here:

* +y is up; the object stands on its lowest point.
* +x is the front: a chair's or sofa's seat faces +x (its back is at -x), an airplane's nose and a car's
  bonnet point to +x; widths (a chair's seat width, a wingspan, a car's track) run along z.
* Normalised like ShapeNet: the axis-aligned bounding box is centred at the origin and its diagonal is 1.

An R2N2 camera at azimuth 0 (on the +x axis) therefore looks at the object's front.

Each part is a closed (watertight) primitive: boxes, cylinders, capsules, ellipsoids and extruded polygons;
an object is their concatenation (parts may interpenetrate, as in many ShapeNet models). Colours are per face:
a per-object palette, one colour per part, with a small per-face jitter. ``mesh.metadata["texture"]`` holds
the parameters of a procedural wood-grain/noise pattern that :func:`surface_texture` turns into a renderer
texture. Everything is a deterministic function of the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import trimesh

#: The categories :func:`make_object` knows, with their ShapeNet synset ids.
CATEGORY_SYNSETS: dict[str, str] = {
    "chair": "03001627",
    "airplane": "02691156",
    "car": "02958343",
    "table": "04379243",
    "sofa": "04256520",
}

Part = tuple[trimesh.Trimesh, tuple[float, float, float]]


# ------------------------------------------------------------------------------------------ primitives
def box(extents: Sequence[float], center: Sequence[float]) -> trimesh.Trimesh:
    """Axis-aligned box with the given (x, y, z) extents centred at ``center``."""
    m = trimesh.creation.box(extents=np.asarray(extents, dtype=np.float64))
    m.apply_translation(np.asarray(center, dtype=np.float64))
    return m


def cylinder(p0: Sequence[float], p1: Sequence[float], radius: float, sections: int = 20) -> trimesh.Trimesh:
    """Closed cylinder of ``radius`` whose axis runs from p0 to p1."""
    return trimesh.creation.cylinder(radius=float(radius), segment=np.array([p0, p1], dtype=np.float64),
                                     sections=int(sections))


def capsule(p0: Sequence[float], p1: Sequence[float], radius: float, count: int = 12) -> trimesh.Trimesh:
    """Capsule (cylinder with hemispherical caps) whose axis runs from p0 to p1."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    m = trimesh.creation.capsule(height=length, radius=float(radius), count=[count, count])
    m.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length))
    m.apply_translation((p0 + p1) / 2.0)
    return m


def ellipsoid(center: Sequence[float], radii: Sequence[float], subdivisions: int = 2) -> trimesh.Trimesh:
    """Axis-aligned ellipsoid (a scaled icosphere)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    m.apply_scale(np.asarray(radii, dtype=np.float64))
    m.apply_translation(np.asarray(center, dtype=np.float64))
    return m


def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon. poly: (K, 2), counter-clockwise -> (K-2, 3) indices."""
    poly = np.asarray(poly, dtype=np.float64)
    idx = list(range(len(poly)))
    tris: list[tuple[int, int, int]] = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3:
        guard += 1
        if guard > 10 * len(poly) ** 2:
            raise ValueError("triangulate_polygon: polygon is not simple or not counter-clockwise")
        n = len(idx)
        for k in range(n):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % n]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if cross(a, b, c) <= 1e-14:
                continue  # reflex or degenerate corner
            if any(cross(a, b, poly[j]) >= 0 and cross(b, c, poly[j]) >= 0 and cross(c, a, poly[j]) >= 0
                   for j in idx if j not in (i0, i1, i2)):
                continue  # another vertex inside: not an ear
            tris.append((i0, i1, i2))
            del idx[k]
            break
    tris.append((idx[0], idx[1], idx[2]))
    return np.asarray(tris, dtype=np.int64)


_PLANES = {"xy": (0, 1, 2), "yz": (1, 2, 0), "zx": (2, 0, 1)}


def extrude(profile: Sequence[Sequence[float]], c0: float, c1: float, plane: str = "xy") -> trimesh.Trimesh:
    """Prism: a simple polygon in a coordinate plane swept along the third axis from c0 to c1.

    profile: (K, 2) points (a, b) of the plane ``"xy"`` (sweep along z), ``"yz"`` (along x) or ``"zx"``
    (along y); either orientation. Returns a closed mesh with outward normals.
    """
    P = np.asarray(profile, dtype=np.float64)
    signed = 0.5 * np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1])
    if signed < 0:
        P = P[::-1]
    K = len(P)
    ia, ib, ic = _PLANES[plane]
    lo, hi = min(c0, c1), max(c0, c1)
    verts = np.zeros((2 * K, 3))
    verts[:K, ia], verts[:K, ib], verts[:K, ic] = P[:, 0], P[:, 1], lo
    verts[K:, ia], verts[K:, ib], verts[K:, ic] = P[:, 0], P[:, 1], hi
    cap = triangulate_polygon(P)
    i = np.arange(K)
    j = (i + 1) % K
    sides = np.concatenate([np.stack([i, j, j + K], 1), np.stack([i, j + K, i + K], 1)])
    faces = np.concatenate([cap[:, ::-1], cap + K, sides])
    return trimesh.Trimesh(verts, faces, process=True)


def rotated(mesh: trimesh.Trimesh, angle: float, axis: Sequence[float], point: Sequence[float]) -> trimesh.Trimesh:
    """``mesh`` rotated by ``angle`` radians about the line through ``point`` along ``axis`` (in place)."""
    mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, axis, point))
    return mesh


# ------------------------------------------------------------------------------------------ palettes
_PALETTES = {
    "wood": [(0.55, 0.36, 0.20), (0.70, 0.52, 0.32), (0.40, 0.25, 0.14), (0.82, 0.68, 0.48)],
    "fabric": [(0.62, 0.12, 0.14), (0.18, 0.30, 0.55), (0.30, 0.48, 0.32), (0.78, 0.74, 0.66),
               (0.35, 0.35, 0.38), (0.85, 0.55, 0.20), (0.50, 0.28, 0.50)],
    "metal": [(0.75, 0.76, 0.78), (0.20, 0.20, 0.22), (0.55, 0.56, 0.60)],
    "paint": [(0.85, 0.10, 0.10), (0.10, 0.25, 0.70), (0.92, 0.92, 0.90), (0.12, 0.12, 0.14),
              (0.75, 0.75, 0.78), (0.90, 0.75, 0.10), (0.15, 0.45, 0.25)],
    "livery": [(0.92, 0.93, 0.95), (0.80, 0.82, 0.86), (0.60, 0.64, 0.70), (0.95, 0.95, 0.90)],
}


def _pick(rng: np.random.Generator, palette: str) -> tuple[float, float, float]:
    options = _PALETTES[palette]
    base = np.asarray(options[int(rng.integers(len(options)))])
    return tuple(np.clip(base * rng.uniform(0.85, 1.15), 0.0, 1.0))  # type: ignore[return-value]


# ------------------------------------------------------------------------------------------ categories
def _chair(rng: np.random.Generator) -> list[Part]:
    seat_w, seat_d = rng.uniform(0.40, 0.56), rng.uniform(0.38, 0.55)  # along z, along x
    seat_t, seat_h = rng.uniform(0.03, 0.08), rng.uniform(0.38, 0.50)
    frame, cushion = _pick(rng, rng.choice(["wood", "metal"])), _pick(rng, rng.choice(["fabric", "wood"]))
    parts: list[Part] = [(box([seat_d, seat_t, seat_w], [0, seat_h, 0]), cushion)]
    y_under = seat_h - seat_t / 2
    if rng.random() < 0.7:  # four legs, square or round, sometimes splayed
        leg = rng.uniform(0.025, 0.05)
        inset = rng.uniform(0.0, 0.04)
        splay = rng.uniform(0.0, 0.04) if rng.random() < 0.4 else 0.0
        round_legs = rng.random() < 0.5
        for sx in (-1, 1):
            for sz in (-1, 1):
                top = np.array([sx * (seat_d / 2 - leg / 2 - inset), y_under, sz * (seat_w / 2 - leg / 2 - inset)])
                foot = top + np.array([sx * splay, -y_under, sz * splay])
                mesh = (cylinder(foot, top, leg / 2, 12) if round_legs else
                        _beam(foot, top, leg))
                parts.append((mesh, frame))
        if rng.random() < 0.4:  # stretchers between the legs
            y = rng.uniform(0.08, 0.2)
            for sz in (-1, 1):
                parts.append((box([seat_d - 2 * inset, leg * 0.6, leg * 0.6], [0, y, sz * (seat_w / 2 - leg / 2 - inset)]),
                              frame))
    else:  # pedestal: a column on a star or disc base
        col_r = rng.uniform(0.025, 0.045)
        base_y = rng.uniform(0.04, 0.08)
        parts.append((cylinder([0, base_y, 0], [0, y_under, 0], col_r, 16), frame))
        if rng.random() < 0.6:
            arms = int(rng.integers(4, 6))
            reach = rng.uniform(0.22, 0.30)
            for k in range(arms):
                a = 2 * math.pi * k / arms
                tip = np.array([reach * math.cos(a), base_y * 0.6, reach * math.sin(a)])
                parts.append((_beam([0, base_y * 0.6, 0], tip, 0.035), frame))
                parts.append((ellipsoid(tip + [0, -base_y * 0.35, 0], [0.025] * 3, 1), frame))
        else:
            parts.append((cylinder([0, 0, 0], [0, base_y * 0.5, 0], rng.uniform(0.18, 0.26), 24), frame))
    # Back
    back_h = rng.uniform(0.30, 0.55)
    back_t = rng.uniform(0.025, 0.06)
    tilt = rng.uniform(0.0, 0.25)
    y0 = seat_h + seat_t / 2
    x_back = -seat_d / 2 + back_t / 2
    pivot = [-seat_d / 2, y0, 0]
    style = rng.choice(["solid", "slatted", "curved"])
    back_parts: list[Part] = []
    if style == "solid":
        back_parts.append((box([back_t, back_h, seat_w * rng.uniform(0.85, 1.0)], [x_back, y0 + back_h / 2, 0]),
                           cushion))
    elif style == "slatted":
        post = rng.uniform(0.025, 0.045)
        for sz in (-1, 1):
            back_parts.append((box([back_t, back_h, post], [x_back, y0 + back_h / 2, sz * (seat_w / 2 - post / 2)]),
                               frame))
        back_parts.append((box([back_t, rng.uniform(0.04, 0.09), seat_w], [x_back, y0 + back_h, 0]), frame))
        n = int(rng.integers(2, 6))
        if rng.random() < 0.5:  # vertical slats
            for zc in np.linspace(-seat_w / 2 + post, seat_w / 2 - post, n + 2)[1:-1]:
                back_parts.append((box([back_t * 0.7, back_h, 0.02 + 0.02 * rng.random()], [x_back, y0 + back_h / 2, zc]),
                                   frame))
        else:  # horizontal rails
            for yc in np.linspace(y0, y0 + back_h, n + 2)[1:-1]:
                back_parts.append((box([back_t * 0.7, 0.03, seat_w - post], [x_back, yc, 0]), frame))
    else:  # curved: an annulus sector wrapping around the back, swept up along y
        radius = seat_w * rng.uniform(0.6, 1.1)
        half = math.asin(min(0.98, (seat_w / 2) / radius))
        angles = np.linspace(-half, half, 12)
        cx = -seat_d / 2 + radius
        outer = np.stack([np.sin(angles) * radius, cx - np.cos(angles) * radius], 1)  # (z, x)
        inner = np.stack([np.sin(angles) * (radius - back_t), cx - np.cos(angles) * (radius - back_t)], 1)
        profile = np.concatenate([outer, inner[::-1]])
        back_parts.append((extrude(profile, y0, y0 + back_h, plane="zx"), cushion))
    for mesh, colour in back_parts:
        parts.append((rotated(mesh, tilt, [0, 0, 1], pivot), colour))
    if rng.random() < 0.4:  # arms: a rest on two posts on each side
        arm_h = rng.uniform(0.16, 0.26)
        arm_w = rng.uniform(0.03, 0.06)
        for sz in (-1, 1):
            z = sz * (seat_w / 2 - arm_w / 2)
            parts.append((box([seat_d * 0.9, arm_w * 0.7, arm_w], [-seat_d * 0.05, y0 + arm_h, z]), frame))
            parts.append((box([arm_w * 0.8, arm_h, arm_w * 0.8], [seat_d * 0.35, y0 + arm_h / 2, z]), frame))
    return parts


def _beam(p0: Sequence[float], p1: Sequence[float], width: float) -> trimesh.Trimesh:
    """A square-section beam from p0 to p1 (a box aligned with the segment)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    m = trimesh.creation.box(extents=[width, width, length])
    m.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length))
    m.apply_translation((p0 + p1) / 2.0)
    return m


def _table(rng: np.random.Generator) -> list[Part]:
    height = rng.uniform(0.55, 0.80)
    top_t = rng.uniform(0.03, 0.07)
    wood, legc = _pick(rng, "wood"), _pick(rng, rng.choice(["wood", "metal"]))
    round_top = rng.random() < 0.35
    parts: list[Part] = []
    if round_top:
        r = rng.uniform(0.35, 0.6)
        parts.append((cylinder([0, height - top_t, 0], [0, height, 0], r, 40), wood))
        half_x = half_z = r * 0.7
    else:
        length, depth = rng.uniform(0.8, 1.7), rng.uniform(0.5, 0.95)  # along z, along x
        parts.append((box([depth, top_t, length], [0, height - top_t / 2, 0]), wood))
        half_x, half_z = depth / 2, length / 2
    y_under = height - top_t
    style = rng.choice(["legs", "pedestal", "trestle"], p=[0.5, 0.25, 0.25] if not round_top else [0.4, 0.6, 0.0])
    if style == "legs":
        leg = rng.uniform(0.035, 0.07)
        inset = rng.uniform(0.02, 0.12) * min(half_x, half_z)
        round_legs = rng.random() < 0.4
        corners = []
        for sx in (-1, 1):
            for sz in (-1, 1):
                c = np.array([sx * (half_x - leg / 2 - inset), 0.0, sz * (half_z - leg / 2 - inset)])
                corners.append(c)
                top = c + [0, y_under, 0]
                parts.append((cylinder(c, top, leg / 2, 14) if round_legs else _beam(c, top, leg), legc))
        if rng.random() < 0.5 and not round_top:  # apron under the top
            ah = rng.uniform(0.05, 0.10)
            for sx in (-1, 1):
                parts.append((box([leg * 0.5, ah, 2 * (half_z - inset) - leg], [sx * (half_x - leg / 2 - inset), y_under - ah / 2, 0]), wood))
            for sz in (-1, 1):
                parts.append((box([2 * (half_x - inset) - leg, ah, leg * 0.5], [0, y_under - ah / 2, sz * (half_z - leg / 2 - inset)]), wood))
        if rng.random() < 0.3 and not round_top:  # lower shelf
            parts.append((box([2 * (half_x - inset), 0.025, 2 * (half_z - inset)], [0, rng.uniform(0.1, 0.2), 0]), wood))
    elif style == "pedestal":
        col_r = rng.uniform(0.04, 0.09)
        parts.append((cylinder([0, 0.03, 0], [0, y_under, 0], col_r, 20), legc))
        if rng.random() < 0.5:
            parts.append((cylinder([0, 0, 0], [0, 0.035, 0], rng.uniform(0.2, 0.32), 32), legc))
        else:  # cross feet
            reach = rng.uniform(0.22, 0.34)
            parts.append((box([2 * reach, 0.04, 0.06], [0, 0.02, 0]), legc))
            parts.append((box([0.06, 0.04, 2 * reach], [0, 0.02, 0]), legc))
    else:  # trestle: two end panels (A or slab) and a stretcher along z
        panel_t = rng.uniform(0.04, 0.07)
        for sz in (-1, 1):
            z = sz * (half_z - rng.uniform(0.08, 0.15))
            if rng.random() < 0.5:
                foot, waist = half_x * rng.uniform(0.7, 0.95), half_x * rng.uniform(0.15, 0.35)
                profile = [(-foot, 0), (foot, 0), (waist, y_under), (-waist, y_under)]  # (x, y)
                parts.append((extrude(profile, z - panel_t / 2, z + panel_t / 2, plane="xy"), legc))
            else:
                parts.append((box([half_x * 1.4, y_under, panel_t], [0, y_under / 2, z]), legc))
                parts.append((box([half_x * 1.8, 0.05, panel_t * 1.6], [0, 0.025, z]), legc))
        parts.append((box([0.06, 0.06, 2 * half_z * 0.8], [0, y_under * rng.uniform(0.25, 0.6), 0]), legc))
    return parts


def _sofa(rng: np.random.Generator) -> list[Part]:
    length, depth = rng.uniform(1.3, 2.2), rng.uniform(0.7, 0.95)  # along z, along x
    foot_h = rng.uniform(0.0, 0.1)
    base_h = rng.uniform(0.18, 0.3)
    fabric, accent = _pick(rng, "fabric"), _pick(rng, rng.choice(["fabric", "wood"]))
    parts: list[Part] = []
    y_base = foot_h + base_h
    parts.append((box([depth, base_h, length], [0, foot_h + base_h / 2, 0]), fabric))
    if foot_h > 0.02:
        for sx in (-1, 1):
            for sz in (-1, 1):
                c = [sx * (depth / 2 - 0.06), 0, sz * (length / 2 - 0.06)]
                parts.append((cylinder(c, [c[0], foot_h + 0.01, c[2]], 0.025, 10), _pick(rng, "wood")))
    back_t = rng.uniform(0.14, 0.25)
    back_h = rng.uniform(0.32, 0.55)
    arm_style = rng.choice(["box", "rolled", "none"], p=[0.5, 0.3, 0.2])
    arm_w = rng.uniform(0.12, 0.22) if arm_style != "none" else 0.0
    arm_h = rng.uniform(0.15, 0.3)
    parts.append((box([back_t, back_h, length], [-depth / 2 + back_t / 2, y_base + back_h / 2, 0]), fabric))
    inner = length - 2 * arm_w
    n = int(rng.integers(1, 4))
    cush_h = rng.uniform(0.08, 0.14)
    gap = 0.01
    cw = (inner - (n - 1) * gap) / n
    for k in range(n):
        z = -inner / 2 + cw / 2 + k * (cw + gap)
        parts.append((box([depth - back_t - 0.02, cush_h, cw], [back_t / 2 + 0.01, y_base + cush_h / 2, z]), accent))
        if rng.random() < 0.7:  # back cushion leaning on the back
            bc = box([0.1, back_h * 0.7, cw], [-depth / 2 + back_t + 0.05, y_base + cush_h + back_h * 0.35, z])
            parts.append((rotated(bc, 0.12, [0, 0, 1], [-depth / 2 + back_t, y_base + cush_h, 0]), accent))
    if arm_style != "none":
        for sz in (-1, 1):
            z = sz * (length / 2 - arm_w / 2)
            parts.append((box([depth, arm_h, arm_w], [0, y_base + arm_h / 2, z]), fabric))
            if arm_style == "rolled":
                parts.append((cylinder([-depth / 2, y_base + arm_h, z], [depth / 2, y_base + arm_h, z], arm_w * 0.6, 18),
                              fabric))
    return parts


def _trapezoid_wing(root_x: float, root_chord: float, tip_chord: float, span: float, sweep: float,
                    thickness: float, y: float, side: int, dihedral: float, z0: float) -> trimesh.Trimesh:
    """A flat wing: a trapezoid in the x-z plane (leading edge at +x) extruded along y, then tilted up."""
    tip_lead = root_x - span * math.tan(sweep)
    profile = [(z0, root_x), (z0, root_x - root_chord), (side * span + z0, tip_lead - tip_chord),
               (side * span + z0, tip_lead)]  # (z, x)
    m = extrude(profile, y - thickness / 2, y + thickness / 2, plane="zx")
    return rotated(m, -side * dihedral, [1, 0, 0], [0, y, z0])


def _airplane(rng: np.random.Generator) -> list[Part]:
    length = 1.0
    # jet airliner, a fighter with a swept delta wing, or a straight-winged light aircraft
    kind = str(rng.choice(["airliner", "delta", "light"], p=[0.5, 0.25, 0.25]))
    r = rng.uniform(0.03, 0.085) if kind == "airliner" else rng.uniform(0.03, 0.06)
    livery, accent = _pick(rng, "livery"), _pick(rng, "paint")
    nose, tail = length / 2, -length / 2
    parts: list[Part] = [(capsule([tail + r, 0, 0], [nose - r, 0, 0], r, 14), livery)]
    if rng.random() < 0.5:  # tapered tail cone
        cone = trimesh.creation.cone(radius=r * 0.9, height=0.25, sections=16)
        cone.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], [-1, 0, 0]))
        parts.append((cone.apply_translation([tail + 0.2, r * 0.1, 0]), livery))
    if kind == "delta":
        span = rng.uniform(0.22, 0.38)
        root_chord = rng.uniform(0.35, 0.55)
        tip_chord = root_chord * rng.uniform(0.05, 0.25)
        sweep = math.radians(rng.uniform(40, 60))
    elif kind == "light":
        span = rng.uniform(0.5, 0.8)
        root_chord = rng.uniform(0.1, 0.18)
        tip_chord = root_chord * rng.uniform(0.6, 1.0)
        sweep = math.radians(rng.uniform(0, 8))
    else:
        span = rng.uniform(0.35, 0.65)
        root_chord = rng.uniform(0.15, 0.3)
        tip_chord = root_chord * rng.uniform(0.25, 0.8)
        sweep = math.radians(rng.uniform(15, 40))
    wing_y = (rng.choice([-0.6, 0.0, 0.6]) if kind != "light" else rng.choice([-0.7, 0.9])) * r
    wing_x = (rng.uniform(-0.02, 0.12) if kind != "delta" else rng.uniform(-0.25, -0.1)) + root_chord / 2
    dihedral = math.radians(rng.uniform(0, 7))
    thick = rng.uniform(0.012, 0.025)
    for side in (-1, 1):
        parts.append((_trapezoid_wing(wing_x, root_chord, tip_chord, span, sweep, thick, wing_y, side, dihedral, 0.0),
                      livery))
    # Tail: a vertical fin (a trapezoid in the x-y plane) and two stabilisers (low or on top of the fin: T-tail)
    fin_h = rng.uniform(0.1, 0.2)
    fin_root = rng.uniform(0.12, 0.2)
    fin_sweep = rng.uniform(0.03, 0.12)
    x0 = tail + 0.04
    fin = [(x0, 0), (x0 + fin_root, 0), (x0 + fin_sweep + fin_root * 0.5, r + fin_h), (x0 + fin_sweep, r + fin_h)]
    parts.append((extrude(fin, -thick / 2, thick / 2, plane="xy"), accent))
    t_tail = rng.random() < 0.25
    stab_y = r + fin_h * 0.95 if t_tail else 0.0
    stab_span = rng.uniform(0.12, 0.22)
    for side in (-1, 1):
        parts.append((_trapezoid_wing(x0 + fin_root * (0.55 if t_tail else 0.8) + (fin_sweep if t_tail else 0),
                                      fin_root * 0.6, fin_root * 0.3, stab_span, math.radians(25), thick * 0.8,
                                      stab_y, side, 0.0, 0.0), accent))
    engines = int(rng.choice([0, 2, 4], p=[0.3, 0.5, 0.2])) if kind == "airliner" else 0
    if engines:
        er = rng.uniform(0.02, 0.035)
        el = rng.uniform(0.1, 0.16)
        spots = [0.35] if engines == 2 else [0.3, 0.62]
        for frac in spots:
            for side in (-1, 1):
                z = side * frac * span
                x = wing_x - z * side * math.tan(sweep) + el * 0.4
                y = wing_y - er - thick
                parts.append((cylinder([x - el, y, z], [x, y, z], er, 14), _pick(rng, "metal")))
    return parts


#: car body types with their (width, body height, cabin height, clearance) ranges: from a low sports car to a
#: van, as ShapeNet's car synset mixes them (the kinds differ in silhouette, not only in size).
_CAR_KINDS: dict[str, tuple[tuple[float, float], ...]] = {
    "sedan": ((0.38, 0.48), (0.14, 0.2), (0.12, 0.18), (0.03, 0.07)),
    "hatch": ((0.38, 0.46), (0.14, 0.2), (0.13, 0.2), (0.03, 0.07)),
    "sports": ((0.42, 0.52), (0.09, 0.13), (0.07, 0.11), (0.015, 0.035)),
    "suv": ((0.40, 0.50), (0.18, 0.26), (0.16, 0.24), (0.06, 0.11)),
    "pickup": ((0.38, 0.48), (0.16, 0.24), (0.13, 0.2), (0.05, 0.1)),
    "van": ((0.38, 0.46), (0.18, 0.26), (0.22, 0.32), (0.04, 0.08)),
}


def _car(rng: np.random.Generator) -> list[Part]:
    length = 1.0
    kind = str(rng.choice(list(_CAR_KINDS)))
    widths, body_hs, cabin_hs, clearances = _CAR_KINDS[kind]
    width = rng.uniform(*widths)
    wheel_r = rng.uniform(0.06, 0.1) if kind != "suv" else rng.uniform(0.09, 0.12)
    clearance = rng.uniform(*clearances)
    body_h = rng.uniform(*body_hs)
    paint, glass, tyre = _pick(rng, "paint"), (0.12, 0.15, 0.2), (0.08, 0.08, 0.08)
    half = length / 2
    y0, y1 = clearance + wheel_r * 0.3, clearance + wheel_r * 0.3 + body_h
    chamf_f, chamf_b = rng.uniform(0.03, 0.09), rng.uniform(0.02, 0.07)
    body = [(-half, y0), (half, y0), (half, y1 - chamf_f), (half - chamf_f * 1.5, y1), (-half + chamf_b, y1),
            (-half, y1 - chamf_b)]
    parts: list[Part] = [(extrude(body, -width / 2, width / 2, plane="xy"), paint)]
    cabin_h = rng.uniform(*cabin_hs)
    cab_w = width * rng.uniform(0.8, 0.92)
    if kind == "pickup":
        front, back = rng.uniform(0.05, 0.2), -rng.uniform(0.0, 0.1)
    elif kind in ("sedan", "sports"):
        front, back = rng.uniform(0.05, 0.22), -rng.uniform(0.12, 0.32)
    elif kind == "van":
        front, back = half - rng.uniform(0.05, 0.2), -half + rng.uniform(0.01, 0.04)
    else:
        front, back = rng.uniform(0.1, 0.22), -half + rng.uniform(0.03, 0.08)
    wind = rng.uniform(0.08, 0.18) if kind != "van" else rng.uniform(0.03, 0.12)
    rear = rng.uniform(0.02, 0.14) if kind not in ("sedan", "sports") else rng.uniform(0.08, 0.2)
    cabin = [(back, y1 - 0.005), (front, y1 - 0.005), (front - wind, y1 + cabin_h), (back + rear, y1 + cabin_h)]
    parts.append((extrude(cabin, -cab_w / 2, cab_w / 2, plane="xy"), glass))
    parts.append((box([abs(front - wind - back - rear) * 0.9, 0.01, cab_w * 1.02],
                      [(front - wind + back + rear) / 2, y1 + cabin_h, 0]), paint))  # roof
    if kind == "pickup":  # open bed walls
        for sz in (-1, 1):
            parts.append((box([half + back - 0.02, 0.06, 0.02], [(-half + back) / 2, y1 + 0.03, sz * (width / 2 - 0.01)]),
                          paint))
    wheelbase = rng.uniform(0.55, 0.7)
    tyre_w = rng.uniform(0.05, 0.08)
    hub = _pick(rng, "metal")
    for x in (wheelbase / 2, -wheelbase / 2):
        for sz in (-1, 1):
            z_out = sz * (width / 2 + tyre_w * 0.3)
            z_in = z_out - sz * tyre_w
            parts.append((cylinder([x, clearance + wheel_r * 0.3, z_in], [x, clearance + wheel_r * 0.3, z_out], wheel_r, 20), tyre))
            parts.append((cylinder([x, clearance + wheel_r * 0.3, z_out - sz * 0.004],
                                   [x, clearance + wheel_r * 0.3, z_out + sz * 0.004], wheel_r * 0.6, 16), hub))
    return parts


_BUILDERS: dict[str, Callable[[np.random.Generator], list[Part]]] = {
    "chair": _chair, "table": _table, "sofa": _sofa, "airplane": _airplane, "car": _car,
}


# ------------------------------------------------------------------------------------------ assembly
def _assemble(parts: list[Part], rng: np.random.Generator) -> trimesh.Trimesh:
    meshes = [m for m, _ in parts]
    colours = np.concatenate([np.tile(np.asarray(c, dtype=np.float64), (len(m.faces), 1)) for m, c in parts])
    mesh = trimesh.util.concatenate(meshes)
    # Per-face jitter: faceted, slightly uneven colour like real materials.
    jitter = 1.0 + 0.05 * rng.standard_normal(len(colours))
    rgb = np.clip(colours * jitter[:, None], 0.0, 1.0)
    rgba = np.concatenate([np.round(rgb * 255), np.full((len(rgb), 1), 255.0)], axis=1).astype(np.uint8)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2.0)
    mesh.apply_scale(1.0 / float(np.linalg.norm(hi - lo)))
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=rgba)
    mesh.metadata["parts"] = len(parts)
    return mesh


def make_object(category: str, rng: np.random.Generator) -> trimesh.Trimesh:
    """A random object of ``category`` in the ShapeNet v1 frame (see the module docstring).

    Returns a ``trimesh.Trimesh`` with per-face colours, ``metadata["parts"]`` (number of parts) and
    ``metadata["texture"]`` (parameters for :func:`surface_texture`). Deterministic given ``rng``'s state.
    """
    if category not in _BUILDERS:
        raise ValueError(f"unknown category {category!r}; known: {sorted(_BUILDERS)}")
    parts = _BUILDERS[category](rng)
    mesh = _assemble(parts, rng)
    direction = rng.standard_normal(3)
    mesh.metadata["texture"] = {
        "direction": (direction / np.linalg.norm(direction)).tolist(),
        "frequency": float(rng.uniform(20.0, 70.0)),
        "amplitude": float(rng.uniform(0.0, 0.12)),
        "phase": float(rng.uniform(0, 2 * math.pi)),
        "noise": float(rng.uniform(0.0, 0.06)),
        "noise_seed": int(rng.integers(2**31)),
    }
    return mesh


def surface_texture(mesh: trimesh.Trimesh) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
    """The procedural texture of a :func:`make_object` mesh: brightness factors for surface points.

    Stripes along a random direction (wood grain / fabric weave) times a fixed per-face noise. Returns a
    function ``(points (P, 3), face_idx (P,)) -> (P,)``, or None for meshes without texture metadata.
    """
    params = mesh.metadata.get("texture") if mesh.metadata else None
    if not params:
        return None
    d = np.asarray(params["direction"])
    freq, amp, phase = params["frequency"], params["amplitude"], params["phase"]
    face_noise = 1.0 + params["noise"] * np.random.default_rng(params["noise_seed"]).standard_normal(len(mesh.faces))

    def texture(points: np.ndarray, face_idx: np.ndarray) -> np.ndarray:
        grain = 1.0 + amp * np.sin(freq * (points @ d) + phase + 0.5 * np.sin(3.1 * freq * points[:, 1]))
        return grain * face_noise[face_idx]

    return texture
