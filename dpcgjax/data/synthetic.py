"""Procedural ShapeNet-like meshes for the eight PCN categories (stand-in for paper IV-A1's data).

Each category has a parameter sampler (`sample_params`) and a builder (`build_mesh`) that turns
the parameters into a mesh from trimesh primitives (boxes, cylinders, frusta, capsules,
ellipsoids, lofts, extrusions), concatenated without CSG. The parameters are plain JSON values
and travel in `mesh.metadata["params"]`, so tests and users can see what varied.

Frame, as ShapeNet/PCN: **+y is up**; vehicles point their nose to **+x** with their width along
z (so a KITTI car, yaw-normalised and y/z-swapped as PCN does, lands in the same frame);
furniture faces +x. `normalize` centres the bounding box at the origin and scales its longest
side to 1, so every model lies in [-0.5, 0.5]^3.

Two varieties (`VARIETIES`). "base" is the embedded benchmark's generator set and its draws are
frozen: the same seed gives the same model forever. "wide" adds sub-types where "base" is
narrow: turboprops and gliders; dining, office, arm chairs and stools; tripod, torchiere,
chandelier and balanced-arm lamps; desks, oval tops and splayed legs; wagons and pickups;
rowboats, yachts and speedboats. Cabinets and sofas are the same in both.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import trimesh

from dpcgjax.data.pcn import CATEGORIES, TAXONOMY

SYNSETS = {name: taxonomy_id for taxonomy_id, name in TAXONOMY.items()}  # name -> synset
N_COMPLETE = 16384  # PCN's ground-truth size
VARIETIES = ("base", "wide")
# A typical longest side in metres, so a simulated LiDAR sees each category at a real scale.
SIZE_M = {
    "airplane": 15.0,
    "cabinet": 1.2,
    "car": 4.5,
    "chair": 0.9,
    "lamp": 1.5,
    "sofa": 2.0,
    "table": 1.4,
    "watercraft": 8.0,
}

Params = dict[str, Any]
Parts = list[trimesh.Trimesh]

# ----------------------------------------------------------------------------------------------
# Primitives. Points are (x, y, z) with y up.
# ----------------------------------------------------------------------------------------------


def box(size: Sequence[float], center: Sequence[float]) -> trimesh.Trimesh:
    """Axis-aligned box with extents `size` (dx, dy, dz) centred at `center`."""
    return trimesh.creation.box(
        extents=size, transform=trimesh.transformations.translation_matrix(center)
    )


def box_span(lo: Sequence[float], hi: Sequence[float]) -> trimesh.Trimesh:
    """Axis-aligned box between corners `lo` and `hi`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return box(np.abs(hi - lo), (lo + hi) / 2)


def cylinder(
    p0: Sequence[float], p1: Sequence[float], radius: float, sections: int = 16
) -> trimesh.Trimesh:
    """Capped cylinder whose axis runs from `p0` to `p1`."""
    return trimesh.creation.cylinder(
        radius=radius, segment=np.array([p0, p1], float), sections=sections
    )


def ring(
    center: Sequence[float], axis: Sequence[float], radius: float, sections: int = 16
) -> np.ndarray:
    """[sections, 3] points on a circle of `radius` around `center`, normal to `axis`."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    t = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    return np.asarray(center, float) + radius * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)


def loft(
    rings: Sequence[np.ndarray] | np.ndarray, cap_start: bool = True, cap_end: bool = True
) -> trimesh.Trimesh:
    """Skin a sequence of closed rings ([S, M, 3], same M) into a tube, fan-capping its ends.

    Lofts give fuselages, hulls, car bodies, wings (two airfoil rings) and lamp shades.
    """
    rings = np.asarray(rings, float)
    s, m = rings.shape[:2]
    idx = np.arange(s * m).reshape(s, m)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = np.roll(idx[1:], -1, axis=1), idx[1:]
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    verts = [rings.reshape(-1, 3)]
    for cap, k, flip in ((cap_start, 0, True), (cap_end, s - 1, False)):
        if not cap:
            continue
        centre = len(verts[0]) + sum(len(v) for v in verts[1:])
        verts.append(rings[k].mean(0, keepdims=True))
        i, j = idx[k], np.roll(idx[k], -1)
        fan = np.stack([np.full(m, centre), j, i] if flip else [np.full(m, centre), i, j], -1)
        faces.append(fan)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)


def frustum(
    p0: Sequence[float], p1: Sequence[float], r0: float, r1: float, sections: int = 16
) -> trimesh.Trimesh:
    """Capped truncated cone from `p0` (radius r0) to `p1` (radius r1); a cone when r1 ~ 0."""
    axis = np.asarray(p1, float) - np.asarray(p0, float)
    return loft([ring(p0, axis, r0, sections), ring(p1, axis, max(r1, 1e-3), sections)])


def capsule(p0: Sequence[float], p1: Sequence[float], radius: float) -> trimesh.Trimesh:
    """Cylinder with hemispherical ends whose axis runs from `p0` to `p1`."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    mesh = trimesh.creation.capsule(
        height=float(np.linalg.norm(axis)), radius=radius, count=[12, 12]
    )
    mesh.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], axis))
    mesh.apply_translation((p0 + p1) / 2)
    return mesh


def ellipsoid(
    center: Sequence[float], radii: Sequence[float], subdivisions: int = 2
) -> trimesh.Trimesh:
    """Ellipsoid with semi-axes `radii` (along x, y, z) centred at `center`."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh.apply_scale(radii)
    mesh.apply_translation(center)
    return mesh


def prism(profile_xy: Sequence[Sequence[float]], z0: float, z1: float) -> trimesh.Trimesh:
    """Extrude a convex polygon in the x-y plane (counter-clockwise [P, 2]) from z0 to z1."""
    profile = np.asarray(profile_xy, float)
    fan = np.stack(
        [
            np.zeros(len(profile) - 2, int),
            np.arange(1, len(profile) - 1),
            np.arange(2, len(profile)),
        ],
        -1,
    )
    mesh = trimesh.creation.extrude_triangulation(profile, fan, height=z1 - z0)
    mesh.apply_translation([0, 0, z0])
    return mesh


def rotated(parts: Parts, angle_deg: float, axis: Sequence[float], pivot: Sequence[float]) -> Parts:
    """`parts` rotated by `angle_deg` about `axis` through `pivot` (right-handed)."""
    rot = trimesh.transformations.rotation_matrix(np.radians(angle_deg), axis, pivot)
    return [p.copy().apply_transform(rot) for p in parts]


def normalize(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Centre the bounding box at the origin and scale its longest side to 1 (as PCN does)."""
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / float(np.max(hi - lo)))
    return mesh


# ----------------------------------------------------------------------------------------------
# Sampling helpers for parameters (plain Python values, so params are JSON-serialisable).
# ----------------------------------------------------------------------------------------------


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _pick(
    rng: np.random.Generator, options: Sequence[Any], p: Sequence[float] | None = None
) -> Any:
    return options[int(rng.choice(len(options), p=p))]


def _leg(p0: Sequence[float], p1: Sequence[float], radius: float, shape: str) -> trimesh.Trimesh:
    """A furniture leg from floor point `p0` up to `p1`: round, square or tapered (thin at p0)."""
    if shape == "square":
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        return box([2 * radius, abs(p1[1] - p0[1]), 2 * radius], (p0 + p1) / 2)
    if shape == "tapered":
        return frustum(p0, p1, 0.5 * radius, radius, sections=12)
    return cylinder(p0, p1, radius, sections=12)


# ----------------------------------------------------------------------------------------------
# Chair: seat, legs (4 / 3 / 5-star swivel), back (solid / vertical / horizontal slats), arms.
# ----------------------------------------------------------------------------------------------


def _chair_params(rng: np.random.Generator, variety: str = "base") -> Params:
    if variety == "wide":
        kind = _pick(rng, ("dining", "office", "armchair", "stool"), p=(0.35, 0.25, 0.2, 0.2))
        if kind != "dining":
            return {
                "office": _office_chair_params,
                "armchair": _armchair_params,
                "stool": _stool_params,
            }[kind](rng)
        return {
            "kind": kind,
            **_frame_chair_params(rng, _pick(rng, ("four", "three"), p=(0.85, 0.15))),
        }
    return _frame_chair_params(rng, _pick(rng, ("four", "three", "star"), p=(0.6, 0.12, 0.28)))


def _frame_chair_params(rng: np.random.Generator, legs: str) -> Params:
    """A framed chair (the base set's only chair): seat, `legs`, a back, maybe arms."""
    return {
        "legs": legs,
        "n_legs": {"four": 4, "three": 3, "star": 5}[legs],
        "leg_shape": "round" if legs == "star" else _pick(rng, ("round", "square", "tapered")),
        "leg_r": _u(rng, 0.015, 0.028),
        "seat_w": _u(rng, 0.42, 0.56),
        "seat_d": _u(rng, 0.40, 0.50),
        "seat_h": _u(rng, 0.40, 0.50),
        "seat_t": _u(rng, 0.03, 0.08),
        "round_seat": bool(rng.random() < (0.7 if legs == "three" else 0.08)),
        "back": _pick(rng, ("solid", "slats_v", "slats_h"), p=(0.55, 0.25, 0.2)),
        "n_slats": int(rng.integers(2, 6)),
        "back_h": _u(rng, 0.30, 0.55),
        "back_t": _u(rng, 0.02, 0.05),
        "back_tilt": _u(rng, 0.0, 18.0),
        "arms": bool(rng.random() < (0.6 if legs == "star" else 0.3)),
        "arm_h": _u(rng, 0.17, 0.26),
        "stretchers": bool(legs == "four" and rng.random() < 0.35),
    }


def _chair(p: Params) -> Parts:
    builders = {"office": _office_chair, "armchair": _armchair, "stool": _stool}
    return builders.get(p.get("kind", "dining"), _frame_chair)(p)


def _star_base(under: float) -> Parts:
    """A five-star swivel base: gas column up to `under`, hub, five spokes, casters."""
    col_r, spoke = 0.028, 0.3
    parts = [
        cylinder([0, 0.06, 0], [0, under, 0], col_r),
        cylinder([0, 0.045, 0], [0, 0.085, 0], 0.045),
    ]
    for a in np.radians(np.arange(5) * 72.0):
        end = [spoke * np.cos(a), 0.05, spoke * np.sin(a)]
        parts += [
            capsule([0, 0.065, 0], end, 0.018),
            ellipsoid([end[0], 0.025, end[2]], [0.025] * 3, 1),
        ]
    return parts


def _frame_chair(p: Params) -> Parts:
    w, d, hs, t, r = p["seat_w"], p["seat_d"], p["seat_h"], p["seat_t"], p["leg_r"]
    under = hs - t
    parts: Parts = []
    if p["round_seat"]:
        parts.append(cylinder([0, under, 0], [0, hs, 0], min(w, d) / 2 * 1.1, sections=24))
    else:
        parts.append(box([d, t, w], [0, hs - t / 2, 0]))
    if p["legs"] == "four":
        ix, iz = d / 2 - r - 0.01, w / 2 - r - 0.01
        if p["round_seat"]:  # legs on the diagonals, inside the disc
            ix = iz = 0.7 * 0.55 * min(w, d) - r
        corners = [(sx * ix, sz * iz) for sx in (1, -1) for sz in (1, -1)]
        parts += [_leg([x, 0, z], [x, under, z], r, p["leg_shape"]) for x, z in corners]
        if p["stretchers"]:
            parts += [
                cylinder([ix, 0.15, sz * iz], [-ix, 0.15, sz * iz], 0.6 * r, 8) for sz in (1, -1)
            ]
    elif p["legs"] == "three":
        rad = 0.42 * min(w, d)
        for a in np.radians([0.0, 120.0, 240.0]):
            top = [rad * np.cos(a), under, rad * np.sin(a)]
            parts.append(_leg([1.25 * top[0], 0, 1.25 * top[2]], top, r, p["leg_shape"]))
    else:
        parts += _star_base(under)
    # The back rises from the rear edge of the seat and leans back about the z axis.
    bt, bh = p["back_t"], p["back_h"]
    bx, base = -d / 2 + bt / 2, hs
    back: Parts = []
    if p["back"] == "solid":
        back.append(box([bt, bh, 0.96 * w], [bx, base + bh / 2, 0]))
    else:
        post, rail = 0.04, 0.06
        back += [
            box([bt, bh, post], [bx, base + bh / 2, sz * (w / 2 - post / 2)]) for sz in (1, -1)
        ]
        back.append(box([bt, rail, w], [bx, base + bh - rail / 2, 0]))
        n = p["n_slats"]
        if p["back"] == "slats_v":
            inner = w - 2 * post
            for k in range(n):
                z = -inner / 2 + inner * (k + 0.5) / n
                back.append(
                    box(
                        [0.6 * bt, bh - rail - 0.05, 0.035],
                        [bx, base + 0.05 + (bh - rail - 0.05) / 2, z],
                    )
                )
        else:
            for k in range(n):
                y = base + 0.08 + (bh - rail - 0.12) * k / max(n - 1, 1)
                back.append(box([0.6 * bt, 0.04, w - 2 * post], [bx, y, 0]))
    parts += rotated(back, p["back_tilt"], [0, 0, 1], [-d / 2, hs, 0])
    if p["arms"]:
        ha = p["arm_h"]
        for sz in (1, -1):
            z = sz * (w / 2 - 0.025)
            parts.append(box([0.035, ha, 0.035], [d / 2 - 0.06, hs + ha / 2, z]))
            parts.append(box([0.85 * d, 0.03, 0.055], [-0.075 * d, hs + ha + 0.015, z]))
    return parts


def _office_chair_params(rng: np.random.Generator) -> Params:
    return {
        "kind": "office",
        "seat_w": _u(rng, 0.46, 0.56),
        "seat_d": _u(rng, 0.42, 0.5),
        "seat_h": _u(rng, 0.44, 0.54),
        "seat_t": _u(rng, 0.06, 0.1),
        "back_h": _u(rng, 0.45, 0.75),
        "back_w": _u(rng, 0.8, 1.0),
        "back_gap": _u(rng, 0.05, 0.12),
        "back_tilt": _u(rng, 5.0, 20.0),
        "arms": bool(rng.random() < 0.75),
        "arm_h": _u(rng, 0.18, 0.26),
        "headrest": bool(rng.random() < 0.25),
    }


def _office_chair(p: Params) -> Parts:
    """A swivel office chair: star base, padded seat, a back on a stem behind it, T-arms."""
    w, d, hs, t = p["seat_w"], p["seat_d"], p["seat_h"], p["seat_t"]
    parts = _star_base(hs - t) + [box([d, t, w], [0, hs - t / 2, 0])]
    bh, bw, gap = p["back_h"], p["back_w"] * w, p["back_gap"]
    back = [
        box([0.07, bh, bw], [-d / 2 - 0.02, hs + gap + bh / 2, 0]),
        box([0.04, gap + 0.04, 0.08], [-d / 2 - 0.02, hs + gap / 2, 0]),
    ]
    if p["headrest"]:
        back.append(box([0.06, 0.12, 0.5 * bw], [-d / 2 - 0.02, hs + gap + bh + 0.1, 0]))
        back.append(box([0.03, 0.06, 0.06], [-d / 2 - 0.02, hs + gap + bh + 0.03, 0]))
    parts += rotated(back, p["back_tilt"], [0, 0, 1], [-d / 2, hs, 0])
    if p["arms"]:
        ha = p["arm_h"]
        for sz in (1, -1):
            z = sz * (w / 2 + 0.03)
            parts.append(box([0.04, ha, 0.03], [-0.05, hs - t / 2 + ha / 2, z]))
            parts.append(box([0.26, 0.03, 0.07], [-0.03, hs - t / 2 + ha, z]))
    return parts


def _armchair_params(rng: np.random.Generator) -> Params:
    """An upholstered club chair: a one-seat sofa's parts with chair proportions, maybe wings."""
    arm = _pick(rng, ("box", "rolled", "slim"), p=(0.45, 0.35, 0.2))
    return {
        "kind": "armchair",
        "n_seats": 1,
        "seat_w": _u(rng, 0.48, 0.6),
        "depth": _u(rng, 0.72, 0.9),
        "seat_h": _u(rng, 0.38, 0.46),
        "cushion_t": _u(rng, 0.08, 0.14),
        "base": _pick(rng, ("legs", "plinth"), p=(0.7, 0.3)),
        "leg_h": _u(rng, 0.06, 0.16),
        "arm": arm,
        "arm_h": _u(rng, 0.55, 0.68),
        "arm_w": _u(rng, 0.05, 0.08) if arm == "slim" else _u(rng, 0.1, 0.18),
        "back_h": _u(rng, 0.8, 1.1),
        "back_t": _u(rng, 0.12, 0.2),
        "back_cushions": bool(rng.random() < 0.5),
        "chaise": False,
        "chaise_len": 0.0,
        "wings": bool(rng.random() < 0.4),
    }


def _armchair(p: Params) -> Parts:
    parts = _sofa(p)
    if p["wings"]:  # a wingback: side panels at head height, from the back forwards
        dd, inner, bt, bh = p["depth"], p["seat_w"], p["back_t"], p["back_h"]
        for sz in (1, -1):
            z = sz * (inner / 2 + p["arm_w"] / 2)
            parts.append(
                box_span(
                    [-dd / 2, p["arm_h"], z - 0.03], [-dd / 2 + bt + 0.22, bh - 0.02, z + 0.03]
                )
            )
    return parts


def _stool_params(rng: np.random.Generator) -> Params:
    bar = bool(rng.random() < 0.55)
    support = _pick(rng, ("legs", "pedestal"), p=(0.7, 0.3))
    return {
        "kind": "stool",
        "round_seat": bool(rng.random() < 0.7),
        "seat_r": _u(rng, 0.15, 0.22),
        "seat_t": _u(rng, 0.03, 0.07),
        "height": _u(rng, 0.62, 0.8) if bar else _u(rng, 0.4, 0.5),
        "support": support,
        "n_legs": int(_pick(rng, (3, 4))),
        "splay": _u(rng, 1.05, 1.4),
        "leg_r": _u(rng, 0.012, 0.022),
        "footrest": bool(bar and rng.random() < 0.8),
        "low_back": bool(bar and rng.random() < 0.25),
    }


def _stool(p: Params) -> Parts:
    """A backless stool (or a bar stool with a low back): seat, splayed legs or a pedestal."""
    rs, h, t = p["seat_r"], p["height"], p["seat_t"]
    under = h - t
    if p["round_seat"]:
        parts = [cylinder([0, under, 0], [0, h, 0], rs, 24)]
    else:
        parts = [box([2 * rs, t, 2 * rs], [0, h - t / 2, 0])]
    foot_y = 0.3 * h
    if p["support"] == "pedestal":
        parts += [
            cylinder([0, 0.02, 0], [0, under, 0], 0.03, 12),
            cylinder([0, 0, 0], [0, 0.025, 0], 0.8 * rs + 0.04, 24),
        ]
        if p["footrest"]:
            ring_ = trimesh.creation.torus(0.75 * rs, 0.012, major_sections=24, minor_sections=8)
            ring_.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            parts += [
                ring_.apply_translation([0, foot_y, 0]),
                box([1.5 * rs, 0.015, 0.02], [0, foot_y, 0]),
            ]
    else:
        n, top_r = p["n_legs"], 0.75 * rs
        angles = np.radians(45.0 + np.arange(n) * 360.0 / n)
        tops = [np.array([top_r * np.cos(a), under, top_r * np.sin(a)]) for a in angles]
        feet = [np.array([p["splay"] * q[0], 0.0, p["splay"] * q[2]]) for q in tops]
        parts += [cylinder(f, q, p["leg_r"], 10) for f, q in zip(feet, tops)]
        if p["footrest"]:  # rungs between neighbouring legs at footrest height
            k = foot_y / under
            mids = [f + k * (q - f) for f, q in zip(feet, tops)]
            parts += [
                cylinder(a, b, 0.7 * p["leg_r"], 8) for a, b in zip(mids, mids[1:] + mids[:1])
            ]
    if p["low_back"]:
        parts.append(box([0.03, 0.18, 1.4 * rs], [-0.9 * rs, h + 0.12, 0]))
        parts += [
            box([0.025, 0.14, 0.025], [-0.85 * rs, h + 0.05, sz * 0.6 * rs]) for sz in (1, -1)
        ]
    return parts


# ----------------------------------------------------------------------------------------------
# Sofa: frame, seat cushions (1-4), back, arms (box / rolled / slim / none), legs or plinth.
# ----------------------------------------------------------------------------------------------


def _sofa_params(rng: np.random.Generator, variety: str = "base") -> Params:
    del variety  # one kind of sofa serves both varieties
    arm = _pick(rng, ("box", "rolled", "slim", "none"), p=(0.4, 0.25, 0.25, 0.1))
    n_seats = int(_pick(rng, (1, 2, 3, 4), p=(0.1, 0.35, 0.4, 0.15)))
    return {
        "n_seats": n_seats,
        "seat_w": _u(rng, 0.5, 0.65),
        "depth": _u(rng, 0.78, 1.0),
        "seat_h": _u(rng, 0.38, 0.48),
        "cushion_t": _u(rng, 0.09, 0.15),
        "base": _pick(rng, ("legs", "plinth")),
        "leg_h": _u(rng, 0.06, 0.16),
        "arm": arm,
        "arm_h": _u(rng, 0.55, 0.70),
        "arm_w": _u(rng, 0.05, 0.08)
        if arm == "slim"
        else (0.0 if arm == "none" else _u(rng, 0.12, 0.22)),
        "back_h": _u(rng, 0.72, 0.98),
        "back_t": _u(rng, 0.14, 0.24),
        "back_cushions": bool(rng.random() < 0.5),
        "chaise": bool(n_seats >= 2 and rng.random() < 0.2),
        "chaise_len": _u(rng, 0.45, 0.7),
    }


def _sofa(p: Params) -> Parts:
    n, sw, dd, hs = p["n_seats"], p["seat_w"], p["depth"], p["seat_h"]
    aw, bt, ct = p["arm_w"], p["back_t"], p["cushion_t"]
    inner = n * sw
    total = inner + 2 * aw
    floor = p["leg_h"] if p["base"] == "legs" else 0.08
    frame_top = hs - ct
    parts: Parts = [box_span([-dd / 2, floor, -inner / 2], [dd / 2, frame_top, inner / 2])]
    if p["base"] == "plinth":
        parts.append(
            box_span(
                [-dd / 2 + 0.04, 0, -total / 2 + 0.04], [dd / 2 - 0.04, floor, total / 2 - 0.04]
            )
        )
    else:
        zs = np.linspace(-total / 2 + 0.05, total / 2 - 0.05, 3 if n >= 3 else 2)
        for x in (dd / 2 - 0.06, -dd / 2 + 0.06):
            parts += [frustum([x, 0, z], [x, floor, z], 0.018, 0.03, 10) for z in zs]
    for k in range(n):  # seat cushions, a small gap between them
        z0 = -inner / 2 + k * sw
        parts.append(box_span([-dd / 2 + bt, frame_top, z0 + 0.005], [dd / 2, hs, z0 + sw - 0.005]))
    parts.append(box_span([-dd / 2, floor, -inner / 2], [-dd / 2 + bt, p["back_h"], inner / 2]))
    if p["back_cushions"]:
        for k in range(n):
            z0 = -inner / 2 + k * sw
            cush = [
                box_span(
                    [-dd / 2 + bt, hs, z0 + 0.01],
                    [-dd / 2 + bt + 0.13, p["back_h"] - 0.05, z0 + sw - 0.01],
                )
            ]
            parts += rotated(cush, 8.0, [0, 0, 1], [-dd / 2 + bt, hs, 0])
    if p["arm"] != "none":
        for sz in (1, -1):
            zin, zout = sz * inner / 2, sz * total / 2
            lo, hi = min(zin, zout), max(zin, zout)
            top = p["arm_h"] - (aw / 2 if p["arm"] == "rolled" else 0.0)
            parts.append(box_span([-dd / 2, floor, lo], [dd / 2, top, hi]))
            if p["arm"] == "rolled":
                zc = (lo + hi) / 2 + sz * 0.01
                parts.append(cylinder([-dd / 2, top, zc], [dd / 2 + 0.02, top, zc], 0.6 * aw, 16))
    if p["chaise"]:  # a chaise longue extends the last seat forwards
        z0 = inner / 2 - sw
        ext = p["chaise_len"]
        parts.append(box_span([dd / 2, floor, z0], [dd / 2 + ext, frame_top, inner / 2]))
        parts.append(
            box_span([dd / 2, frame_top, z0 + 0.005], [dd / 2 + ext, hs, inner / 2 - 0.005])
        )
        if p["base"] == "legs":
            parts += [
                frustum(
                    [dd / 2 + ext - 0.06, 0, z], [dd / 2 + ext - 0.06, floor, z], 0.018, 0.03, 10
                )
                for z in (z0 + 0.05, inner / 2 - 0.05)
            ]
    return parts


# ----------------------------------------------------------------------------------------------
# Table: rectangular or round top; four legs / pedestal / trestle; optional apron and shelf.
# ----------------------------------------------------------------------------------------------


def _table_params(rng: np.random.Generator, variety: str = "base") -> Params:
    if variety == "wide":
        kind = _pick(rng, ("coffee", "dining", "bar", "desk"), p=(0.25, 0.45, 0.1, 0.2))
        top = (
            "rect" if kind == "desk" else _pick(rng, ("rect", "round", "oval"), p=(0.55, 0.3, 0.15))
        )
        supports = ("legs", "pedestal", "trestle", "splayed")
        support_p = {
            "rect": (0.4, 0.15, 0.2, 0.25),
            "round": (0.35, 0.45, 0.0, 0.2),
            "oval": (0.4, 0.3, 0.0, 0.3),
        }[top]
        support = "desk" if kind == "desk" else _pick(rng, supports, p=support_p)
    else:
        kind = _pick(rng, ("coffee", "dining", "bar"), p=(0.25, 0.6, 0.15))
        top = _pick(rng, ("rect", "round"), p=(0.7, 0.3))
        support_p = (0.55, 0.25, 0.2) if top == "rect" else (0.5, 0.5, 0.0)
        support = _pick(rng, ("legs", "pedestal", "trestle"), p=support_p)
    length = _u(rng, 0.8, 1.8) if kind != "bar" else _u(rng, 0.6, 1.0)
    params = {
        "kind": kind,
        "top": top,
        "support": support,
        "height": {
            "coffee": _u(rng, 0.35, 0.5),
            "dining": _u(rng, 0.68, 0.78),
            "bar": _u(rng, 0.95, 1.1),
        }[kind if kind != "desk" else "dining"],
        "length": length,
        "width": length * _u(rng, 0.45, 1.0),
        "top_t": _u(rng, 0.02, 0.06),
        "leg_shape": _pick(rng, ("round", "square", "tapered")),
        "leg_r": _u(rng, 0.02, 0.045),
        "apron": bool(support == "legs" and rng.random() < 0.5),
        "shelf": bool(support in ("legs", "trestle") and rng.random() < 0.3),
        "pedestal_foot": _pick(rng, ("disk", "cross")),
    }
    if kind == "desk":  # a writing desk: shallow, a drawer pedestal at one end
        params.update(
            length=_u(rng, 1.0, 1.6),
            width=_u(rng, 0.5, 0.75),
            drawers=int(rng.integers(2, 5)),
            modesty=bool(rng.random() < 0.6),
            two_pedestals=bool(rng.random() < 0.3),
        )
    return params


def _desk_support(p: Params, under: float) -> Parts:
    """A drawer pedestal at +x (two with `two_pedestals`, else a panel leg at -x), fronts to +z."""
    lx, lz = p["length"], p["width"]
    pw = min(0.42, 0.32 * lx)
    parts: Parts = []
    for sx in (1, -1):
        x = sx * (lx / 2 - pw / 2 - 0.02)
        if sx > 0 or p["two_pedestals"]:
            parts.append(
                box_span([x - pw / 2, 0, -lz / 2 + 0.03], [x + pw / 2, under, lz / 2 - 0.04])
            )
            fronts = _panel_grid(0.0, 0.02, under - 0.02, pw, p["drawers"], 1, "bar", door=False)
            turn = trimesh.transformations.rotation_matrix(-np.pi / 2, [0, 1, 0])
            for part in fronts:  # the grid faces +x; turn it to face +z and move it to the pedestal
                part.apply_transform(turn)
                part.apply_translation([x, 0, lz / 2 - 0.04])
            parts += fronts
        else:
            parts.append(box_span([x - 0.02, 0, -lz / 2 + 0.03], [x + 0.02, under, lz / 2 - 0.04]))
    if p["modesty"]:
        parts.append(
            box_span(
                [-lx / 2 + 0.04, 0.3 * under, -lz / 2 + 0.03],
                [lx / 2 - 0.04, under, -lz / 2 + 0.05],
            )
        )
    return parts


def _table(p: Params) -> Parts:
    h, tt, r = p["height"], p["top_t"], p["leg_r"]
    under = h - tt
    if p["top"] == "round":
        rad = p["length"] / 2
        parts: Parts = [cylinder([0, under, 0], [0, h, 0], rad, sections=32)]
        hx = hz = rad * 0.62
    elif p["top"] == "oval":
        lx, lz = p["length"], p["width"]
        top = cylinder([0, under, 0], [0, h, 0], 0.5, sections=40)
        top.apply_scale([lx, 1.0, lz])
        parts = [top]
        hx, hz = 0.3 * lx, 0.3 * lz
    else:
        lx, lz = p["length"], p["width"]
        parts = [box([lx, tt, lz], [0, h - tt / 2, 0])]
        hx, hz = lx / 2 - r - 0.05, lz / 2 - r - 0.05
    if p["support"] == "desk":
        return parts + _desk_support(p, under)
    if p["support"] == "splayed":  # mid-century legs, their feet pushed out past the corners
        corners = [(sx * hx, sz * hz) for sx in (1, -1) for sz in (1, -1)]
        parts += [
            frustum(
                [1.12 * x + np.sign(x) * 0.04, 0, 1.12 * z + np.sign(z) * 0.04],
                [x, under, z],
                0.45 * r,
                r,
                12,
            )
            for x, z in corners
        ]
    elif p["support"] == "legs":
        corners = [(sx * hx, sz * hz) for sx in (1, -1) for sz in (1, -1)]
        parts += [_leg([x, 0, z], [x, under, z], r, p["leg_shape"]) for x, z in corners]
        if p["apron"]:
            ah = 0.07
            parts += [box([2 * hx, ah, 0.02], [0, under - ah / 2, sz * hz]) for sz in (1, -1)]
            parts += [box([0.02, ah, 2 * hz], [sx * hx, under - ah / 2, 0]) for sx in (1, -1)]
    elif p["support"] == "pedestal":
        col_r = 0.03 + 0.04 * min(1.0, p["length"] / 1.5)
        parts.append(cylinder([0, 0.03, 0], [0, under, 0], col_r, 20))
        foot = max(0.22, 0.55 * min(hx, hz) + 0.12)
        if p["pedestal_foot"] == "disk":
            parts.append(cylinder([0, 0, 0], [0, 0.03, 0], foot, 28))
        else:
            for a in np.radians([45.0, 135.0, 225.0, 315.0]):
                parts.append(
                    capsule([0, 0.03, 0], [foot * np.cos(a), 0.025, foot * np.sin(a)], 0.025)
                )
    else:  # trestle: two end boards on feet, joined by a stretcher
        tx = hx
        for sx in (1, -1):
            parts.append(
                box([0.05, under - 0.05, 1.2 * hz], [sx * tx, 0.05 + (under - 0.05) / 2, 0])
            )
            parts.append(box([0.09, 0.05, 2 * hz + 0.1], [sx * tx, 0.025, 0]))
        parts.append(box([2 * tx, 0.06, 0.05], [0, 0.3 * under, 0]))
    if p["shelf"]:
        parts.append(box([2 * hx, 0.02, 2 * hz], [0, 0.18 * h + 0.05, 0]))
    return parts


# ----------------------------------------------------------------------------------------------
# Cabinet: body, front of drawers / doors / both / open shelves, plinth or legs, optional top.
# ----------------------------------------------------------------------------------------------


def _cabinet_params(rng: np.random.Generator, variety: str = "base") -> Params:
    del variety  # one kind of cabinet serves both varieties
    width, height = _u(rng, 0.4, 1.2), _u(rng, 0.4, 1.8)
    return {
        "width": width,
        "height": height,
        "depth": _u(rng, 0.35, 0.6),
        "base": _pick(rng, ("plinth", "legs", "none"), p=(0.45, 0.35, 0.2)),
        "base_h": _u(rng, 0.05, 0.18),
        "front": _pick(rng, ("drawers", "doors", "mixed", "open"), p=(0.3, 0.35, 0.2, 0.15)),
        "drawer_rows": int(rng.integers(2, 7)),
        "columns": 2 if width > 0.8 else 1,
        "door_rows": 2 if height > 1.2 and rng.random() < 0.5 else 1,
        "handle": _pick(rng, ("bar", "knob")),
        "top_slab": bool(rng.random() < 0.4),
        "n_shelves": int(rng.integers(2, 6)),
    }


def _panel_grid(
    x: float, y0: float, y1: float, w: float, rows: int, cols: int, handle: str, door: bool
) -> Parts:
    """Front panels (drawer fronts or doors) on the plane x, tiling y0..y1 x [-w/2, w/2]."""
    parts: Parts = []
    gap, th = 0.02, 0.02
    ph, pw = (y1 - y0) / rows, w / cols
    for i in range(rows):
        for j in range(cols):
            yc, zc = y0 + (i + 0.5) * ph, -w / 2 + (j + 0.5) * pw
            parts.append(box([th, ph - gap, pw - gap], [x + th / 2, yc, zc]))
            # doors carry their handle by the inner edge; drawers at the top centre
            hz = zc + (0.35 * pw if j % 2 == 0 else -0.35 * pw) if door and cols > 1 else zc
            hz = zc + 0.35 * pw if door and cols == 1 else hz
            hy = yc if door else yc + 0.25 * ph
            if handle == "knob":
                parts.append(ellipsoid([x + th + 0.015, hy, hz], [0.016] * 3, 1))
            elif door:
                parts.append(box([0.03, min(0.3, 0.5 * ph), 0.02], [x + th + 0.015, hy, hz]))
            else:
                parts.append(box([0.03, 0.02, min(0.25, 0.5 * pw)], [x + th + 0.015, hy, hz]))
    return parts


def _cabinet(p: Params) -> Parts:
    w, h, d = p["width"], p["height"], p["depth"]
    b = 0.0 if p["base"] == "none" else p["base_h"]
    parts: Parts = []
    if p["front"] == "open":  # shelving: sides, top, bottom, back, shelves
        t = 0.02
        parts += [
            box_span(
                [-d / 2, b, sz * w / 2 - (t if sz > 0 else 0)],
                [d / 2, b + h, sz * w / 2 + (0 if sz > 0 else t)],
            )
            for sz in (1, -1)
        ]
        parts += [box_span([-d / 2, y, -w / 2], [d / 2, y + t, w / 2]) for y in (b, b + h - t)]
        parts.append(box_span([-d / 2, b, -w / 2], [-d / 2 + t, b + h, w / 2]))
        n = p["n_shelves"]
        parts += [
            box_span(
                [-d / 2, b + h * k / (n + 1), -w / 2],
                [d / 2 - 0.02, b + h * k / (n + 1) + t, w / 2],
            )
            for k in range(1, n + 1)
        ]
    else:
        parts.append(box_span([-d / 2, b, -w / 2], [d / 2, b + h, w / 2]))
        cols = p["columns"]
        if p["front"] == "drawers":
            parts += _panel_grid(
                d / 2, b, b + h, w, p["drawer_rows"], cols, p["handle"], door=False
            )
        elif p["front"] == "doors":
            parts += _panel_grid(
                d / 2, b, b + h, w, p["door_rows"], cols if w > 0.5 else 1, p["handle"], door=True
            )
        else:  # a row of drawers over doors
            split = b + h - min(0.22, 0.3 * h)
            parts += _panel_grid(d / 2, split, b + h, w, 1, cols, p["handle"], door=False)
            parts += _panel_grid(
                d / 2, b, split, w, 1, cols if w > 0.5 else 1, p["handle"], door=True
            )
    if p["base"] == "plinth":
        parts.append(box_span([-d / 2 + 0.02, 0, -w / 2 + 0.03], [d / 2 - 0.04, b, w / 2 - 0.03]))
    elif p["base"] == "legs":
        for sx in (1, -1):
            for sz in (1, -1):
                x, z = sx * (d / 2 - 0.04), sz * (w / 2 - 0.04)
                parts.append(frustum([x, 0, z], [x, b, z], 0.012, 0.022, 10))
    if p["top_slab"]:
        parts.append(box([d + 0.04, 0.03, w + 0.04], [0.01, b + h + 0.015, 0]))
    return parts


# ----------------------------------------------------------------------------------------------
# Car: a lofted body whose side profile (hood, windscreen, roof, rear) sets sedan / hatchback /
# SUV / van / sports; the cabin narrows above the belt line; four wheels.
# ----------------------------------------------------------------------------------------------

# Cabin key stations (fractions of length from the nose): windscreen base, roof start, roof end,
# rear base.
_CAR_PROFILES = {
    "sedan": (0.30, 0.45, 0.70, 0.86),
    "hatch": (0.30, 0.44, 0.85, 0.99),
    "suv": (0.24, 0.36, 0.95, 1.0),
    "van": (0.08, 0.20, 0.97, 1.0),
    "sports": (0.38, 0.52, 0.68, 0.92),
    "wagon": (0.30, 0.44, 0.92, 0.99),
    "pickup": (0.26, 0.37, 0.55, 0.58),  # a cab only; the open bed behind it is built apart
}
_CAR_BODIES = {
    "base": (("sedan", "hatch", "suv", "van", "sports"), (0.32, 0.2, 0.22, 0.12, 0.14)),
    "wide": (tuple(_CAR_PROFILES), (0.2, 0.12, 0.18, 0.14, 0.1, 0.1, 0.16)),
}
_PICKUP_CAB_END = 0.6  # fraction of the length from the nose where the cab ends and the bed starts


def _car_params(rng: np.random.Generator, variety: str = "base") -> Params:
    bodies, probs = _CAR_BODIES[variety]
    body = _pick(rng, bodies, p=probs)
    roof = {
        "sedan": (0.27, 0.31),
        "hatch": (0.28, 0.33),
        "suv": (0.35, 0.40),
        "van": (0.40, 0.48),
        "sports": (0.22, 0.25),
        "wagon": (0.28, 0.32),
        "pickup": (0.34, 0.39),
    }
    belt = {
        "sedan": (0.17, 0.20),
        "hatch": (0.17, 0.20),
        "suv": (0.22, 0.25),
        "van": (0.20, 0.24),
        "sports": (0.14, 0.16),
        "wagon": (0.17, 0.20),
        "pickup": (0.22, 0.25),
    }
    tall = body in ("suv", "van", "pickup")
    return {
        "body": body,
        "width": _u(rng, 0.38, 0.46),
        "roof_h": _u(rng, *roof[body]),
        "belt_h": _u(rng, *belt[body]),
        "clearance": _u(rng, 0.06, 0.09) if tall else _u(rng, 0.03, 0.05),
        "wheel_r": _u(rng, 0.075, 0.095) if tall else _u(rng, 0.062, 0.08),
        "cabin_narrow": _u(rng, 0.78, 0.9),
        "nose_drop": _u(rng, 0.02, 0.06),
        "spoiler": bool(body in ("sedan", "sports") and rng.random() < 0.3),
        "roof_rack": bool(tall and rng.random() < 0.35),
    }


def _car(p: Params) -> Parts:
    a, b, c, e = _CAR_PROFILES[p["body"]]
    w, yb, yr, cl = p["width"] / 2, p["belt_h"], p["roof_h"], p["clearance"]
    us = np.unique(
        np.round(
            np.concatenate([[0.0, 0.03, 0.1, 0.97, 1.0], np.linspace(0, 1, 21), [a, b, c, e]]), 4
        )
    )
    pickup = p["body"] == "pickup"
    if pickup:
        us = us[us <= _PICKUP_CAB_END]
    stations = []
    for u in us:
        roof = (
            yb
            + 0.004
            + np.interp(u, [0, a, b, c, e, 1.0001], [0, 0, 1, 1, 0, 0]) * (yr - yb - 0.004)
        )
        if e >= 0.99 and u >= e:  # square-backed bodies keep their roof to the rear face
            roof = yr
        belt = yb - p["nose_drop"] * max(0.0, 1 - u / 0.12) - 0.02 * max(0.0, (u - 0.9) / 0.1)
        roof = max(roof, belt + 0.004)
        ww = w * (0.88 + 0.12 * min(1.0, u / 0.12, (1 - u) / 0.06 if not pickup else 1.0))
        k = p["cabin_narrow"]
        x = 0.5 - u  # nose at +x
        sec = [
            (-ww + 0.02, cl),
            (ww - 0.02, cl),
            (ww, cl + 0.03),
            (ww, belt),
            (k * ww, roof),
            (-k * ww, roof),
            (-ww, belt),
            (-ww, cl + 0.03),
        ]
        stations.append([(x, y, z) for z, y in sec])
    parts: Parts = [loft(stations)]
    r = p["wheel_r"]
    for u in (0.17, 0.80):
        for sz in (1, -1):
            z0 = sz * (w - 0.055)
            parts.append(cylinder([0.5 - u, r, z0], [0.5 - u, r, z0 + sz * 0.065], r, 20))
    if p["spoiler"]:
        parts.append(box([0.04, 0.012, 1.7 * w], [0.5 - 0.97, yb + 0.05, 0]))
        parts += [
            box([0.015, 0.045, 0.015], [0.5 - 0.97, yb + 0.025, sz * 0.7 * w]) for sz in (1, -1)
        ]
    if p["roof_rack"]:
        parts += [
            box([0.5 * (c - b) + 0.2, 0.015, 0.02], [0.5 - (b + c) / 2, yr + 0.015, sz * 0.7 * w])
            for sz in (1, -1)
        ]
    if pickup:
        parts += _pickup_bed(w, yb, cl)
    return parts


def _pickup_bed(w: float, belt: float, clearance: float) -> Parts:
    """An open load bed behind the cab: chassis block, floor, side walls, tailgate to the belt."""
    x0, x1, t = 0.5 - _PICKUP_CAB_END, -0.5, 0.02
    floor = clearance + 0.07
    parts = [box_span([x1, clearance, -w + 0.01], [x0, floor, w - 0.01])]
    parts += [
        box_span(
            [x1, floor, sz * w - (t if sz > 0 else 0)], [x0, belt, sz * w + (0 if sz > 0 else t)]
        )
        for sz in (1, -1)
    ]
    parts.append(box_span([x1, floor, -w], [x1 + t, belt, w]))
    return parts


# ----------------------------------------------------------------------------------------------
# Watercraft: lofted hull (V or round bilge, transom or pointed stern); motorboat cabin,
# sailboat mast and sails, ship superstructure and funnels, or a bare canoe.
# ----------------------------------------------------------------------------------------------


_WATERCRAFT_KINDS = {
    "base": (("motorboat", "sailboat", "ship", "canoe"), (0.32, 0.3, 0.28, 0.1)),
    "wide": (
        ("motorboat", "sailboat", "ship", "canoe", "rowboat", "yacht", "speedboat"),
        (0.16, 0.14, 0.16, 0.1, 0.14, 0.14, 0.16),
    ),
}


def _watercraft_params(rng: np.random.Generator, variety: str = "base") -> Params:
    kinds, probs = _WATERCRAFT_KINDS[variety]
    kind = _pick(rng, kinds, p=probs)
    beam = {
        "motorboat": (0.28, 0.38),
        "sailboat": (0.25, 0.32),
        "ship": (0.12, 0.17),
        "canoe": (0.1, 0.15),
        "rowboat": (0.3, 0.4),
        "yacht": (0.26, 0.33),
        "speedboat": (0.3, 0.38),
    }[kind]
    depth = {
        "motorboat": (0.14, 0.2),
        "sailboat": (0.1, 0.14),
        "ship": (0.1, 0.14),
        "canoe": (0.05, 0.08),
        "rowboat": (0.1, 0.14),
        "yacht": (0.1, 0.14),
        "speedboat": (0.12, 0.16),
    }[kind]
    params = {
        "kind": kind,
        "beam": _u(rng, *beam),
        "depth": _u(rng, *depth),
        "sheer": _u(rng, 0.02, 0.07),
        "hull": _pick(rng, ("v", "round")),
        "bow_len": _u(rng, 0.3, 0.5),
        "transom": _u(rng, 0.6, 0.9)
        if kind in ("motorboat", "ship")
        else (_u(rng, 0.4, 0.75) if kind == "sailboat" else 0.03),
        "cabin_len": _u(rng, 0.22, 0.38),
        "cabin_h": _u(rng, 0.1, 0.16),
        "mast_h": _u(rng, 0.8, 1.2),
        "jib": bool(rng.random() < 0.7),
        "decks": int(rng.integers(1, 4)),
        "funnels": int(rng.integers(1, 3)),
    }
    if kind in ("rowboat", "yacht", "speedboat"):  # the wide set's kinds; their transoms differ
        params.update(
            transom={
                "rowboat": _u(rng, 0.45, 0.7),
                "yacht": _u(rng, 0.45, 0.8),
                "speedboat": _u(rng, 0.75, 0.95),
            }[kind],
            thwarts=int(rng.integers(2, 4)),
            oars=bool(rng.random() < 0.5),
            outboard=bool(rng.random() < 0.7),
        )
        if kind == "speedboat":
            params["hull"] = "v"
    return params


def _hull_half_width(u: float, p: Params) -> float:
    """Hull half-width at station u (0 = bow, 1 = stern)."""
    bow = np.sin(np.pi / 2 * min(u / p["bow_len"], 1.0))
    stern = 1 - (1 - p["transom"]) * max(0.0, (u - 0.6) / 0.4) ** 2
    return max(0.004, p["beam"] / 2 * bow * stern)


def _watercraft(p: Params) -> Parts:
    dep, q = p["depth"], (1.1 if p["hull"] == "v" else 3.0)
    stations = []
    for u in np.linspace(0, 1, 21) ** 1.3:  # denser stations where the bow curves
        w = _hull_half_width(u, p)
        deck = dep + p["sheer"] * (1 - u) ** 2
        keel = 0.7 * dep * max(0.0, 1 - u / 0.3) ** 2  # the forefoot rises towards the bow
        t = np.linspace(0, np.pi, 11)
        z, y = w * np.cos(t), keel + (deck - keel) * np.abs(np.cos(t)) ** q
        section = np.stack([np.full_like(t, 0.5 - u), y, z], -1)
        if p["kind"] == "rowboat":  # an open hull: the inner skin runs back under the gunwale
            inner = section[::-1] * [1.0, 1.0, 0.88]
            inner[:, 1] = np.maximum(inner[:, 1], keel + 0.025)  # the floor boards above the keel
            section = np.concatenate([section, inner])
        stations.append(section)
    parts: Parts = [loft(stations)]
    kind, beam = p["kind"], p["beam"]
    if kind == "motorboat":  # a cabin with a raked windscreen, centred a little aft
        x0 = 0.5 - 0.3
        x1 = x0 - p["cabin_len"]
        hc = p["cabin_h"]
        prof = [
            (x1, dep - 0.01),
            (x0 + 0.02, dep - 0.01),
            (x0 - 0.6 * p["cabin_len"] * 0.5, dep + hc),
            (x1 + 0.02, dep + hc),
        ]
        parts.append(prism(prof, -0.36 * beam, 0.36 * beam))
    elif kind == "sailboat":
        parts += _sail_rig(p)
    elif (
        kind == "yacht"
    ):  # a cruising yacht: a raised cabin trunk and windows forward, then the rig
        x0, x1, hc = 0.5 - 0.22, 0.5 - 0.62, 0.45 * p["cabin_h"]
        prof = [(x1, dep - 0.01), (x0, dep - 0.01), (x0 - 0.08, dep + hc), (x1 + 0.02, dep + hc)]
        parts.append(prism(prof, -0.3 * beam, 0.3 * beam))
        parts += [
            box([0.05, 0.6 * hc, 0.004], [x0 - 0.14 - 0.08 * k, dep + 0.5 * hc, sz * 0.3 * beam])
            for k in range(3)
            for sz in (1, -1)
        ]
        parts += _sail_rig(p)
    elif kind == "rowboat":  # thwarts (bench seats) across the open hull, oars along it
        for k in range(p["thwarts"]):
            u = 0.3 + 0.45 * k / max(p["thwarts"] - 1, 1)
            w = 0.9 * _hull_half_width(u, p)
            parts.append(box([0.06, 0.015, 2 * w], [0.5 - u, 0.8 * dep, 0]))
        if p["oars"]:
            for sz in (1, -1):
                z = sz * 0.85 * _hull_half_width(0.5, p)
                parts += [
                    cylinder([0.25, dep + 0.01, z], [-0.2, dep + 0.01, z], 0.006, 8),
                    box([0.12, 0.004, 0.03], [-0.26, dep + 0.01, z]),
                ]
    elif kind == "speedboat":  # open cockpit behind a raked windscreen, seats, outboard motor
        xw = 0.5 - 0.38
        wz = 0.8 * _hull_half_width(0.38, p)
        parts.append(
            prism(
                [
                    (xw, dep - 0.01),
                    (xw + 0.01, dep - 0.01),
                    (xw - 0.06, dep + 0.07),
                    (xw - 0.07, dep + 0.07),
                ],
                -wz,
                wz,
            )
        )
        for sz in (1, -1):
            parts.append(box([0.1, 0.06, 0.3 * beam], [xw - 0.16, dep + 0.02, sz * 0.2 * beam]))
            parts.append(box([0.025, 0.1, 0.3 * beam], [xw - 0.22, dep + 0.06, sz * 0.2 * beam]))
        parts.append(box([0.28, 0.02, 0.6 * beam], [0.5 - 0.72, dep + 0.01, 0]))
        if p["outboard"]:
            parts += [
                box([0.07, 0.09, 0.06], [-0.5 - 0.03, dep + 0.05, 0]),
                box([0.025, 0.16, 0.03], [-0.5 - 0.03, dep - 0.07, 0]),
            ]
    elif kind == "ship":  # stacked superstructure decks aft of midships, then funnels
        x_aft = 0.5 - 0.62
        for k in range(p["decks"]):
            ln, wd = 0.3 - 0.07 * k, 0.8 * beam - 0.1 * beam * k
            y0 = dep - 0.005 + 0.055 * k
            parts.append(
                box_span([x_aft - ln / 2, y0, -wd / 2], [x_aft + ln / 2, y0 + 0.055, wd / 2])
            )
        ytop = dep + 0.055 * p["decks"]
        for f in range(p["funnels"]):
            xf = x_aft - 0.05 - 0.08 * f
            parts.append(frustum([xf, ytop - 0.01, 0], [xf, ytop + 0.07, 0], 0.025, 0.02, 12))
        parts.append(cylinder([x_aft + 0.12, ytop, 0], [x_aft + 0.12, ytop + 0.12, 0], 0.005, 8))
    return parts


def _sail_rig(p: Params) -> Parts:
    """Mast, boom, mainsail, jib (maybe), a cockpit coaming and a fin keel."""
    dep, beam = p["depth"], p["beam"]
    xm = 0.5 - 0.4
    top = dep + p["mast_h"] * 0.55
    parts = [
        cylinder([xm, dep, 0], [xm, top, 0], 0.008, 10),
        cylinder([xm, dep + 0.06, 0], [xm - 0.38, dep + 0.06, 0], 0.006, 8),  # boom
        prism(
            [(xm - 0.01, dep + 0.07), (xm - 0.37, dep + 0.07), (xm - 0.01, top - 0.02)],
            -0.003,
            0.003,
        ),
    ]
    if p["jib"]:
        parts.append(
            prism(
                [(0.5 - 0.03, dep + 0.05), (xm + 0.01, dep + 0.05), (xm + 0.01, top - 0.06)],
                -0.003,
                0.003,
            )
        )
    parts.append(
        box_span([xm - 0.3, dep - 0.01, -0.18 * beam], [xm + 0.02, dep + 0.04, 0.18 * beam])
    )
    parts.append(
        prism(
            [(0.5 - 0.42, 0.0), (0.5 - 0.58, 0.0), (0.5 - 0.56, -0.12), (0.5 - 0.48, -0.12)],
            -0.008,
            0.008,
        )
    )
    return parts


# ----------------------------------------------------------------------------------------------
# Airplane: lofted fuselage, swept tapered wings with dihedral, tail (conventional / T / twin),
# engines (none, 2 or 4 under the wings, 2 at the rear), canopy or propeller per type.
# ----------------------------------------------------------------------------------------------


_AIRPLANE_KINDS = {
    "base": (("airliner", "bizjet", "fighter", "light"), (0.4, 0.2, 0.2, 0.2)),
    "wide": (
        ("airliner", "bizjet", "fighter", "light", "turboprop", "glider"),
        (0.26, 0.12, 0.14, 0.16, 0.16, 0.16),
    ),
}


def _airplane_params(rng: np.random.Generator, variety: str = "base") -> Params:
    kinds, probs = _AIRPLANE_KINDS[variety]
    kind = _pick(rng, kinds, p=probs)
    # fus_r, span, root chord, taper, sweep, dihedral, wing position, wing height (x fus_r)
    ranges = {
        "airliner": (
            (0.045, 0.065),
            (0.85, 1.1),
            (0.15, 0.22),
            (0.25, 0.4),
            (25, 38),
            (3, 7),
            (0.33, 0.42),
            -0.6,
        ),
        "bizjet": (
            (0.04, 0.055),
            (0.7, 0.9),
            (0.14, 0.2),
            (0.3, 0.45),
            (20, 32),
            (2, 5),
            (0.45, 0.55),
            -0.6,
        ),
        "fighter": (
            (0.035, 0.05),
            (0.45, 0.65),
            (0.28, 0.4),
            (0.05, 0.2),
            (40, 60),
            (-5, 0),
            (0.36, 0.46),
            0.0,
        ),
        "light": (
            (0.045, 0.06),
            (0.9, 1.2),
            (0.12, 0.16),
            (0.6, 1.0),
            (0, 6),
            (1, 4),
            (0.25, 0.32),
            0.75,
        ),
        "turboprop": (
            (0.045, 0.06),
            (0.9, 1.15),
            (0.12, 0.17),
            (0.5, 0.8),
            (0, 5),
            (1, 5),
            (0.3, 0.38),
            -0.6,
        ),
        "glider": (
            (0.028, 0.04),
            (1.4, 1.9),
            (0.08, 0.11),
            (0.35, 0.55),
            (0, 3),
            (2, 5),
            (0.28, 0.34),
            0.6,
        ),
    }[kind]
    engines = {
        "airliner": int(_pick(rng, (2, 4), p=(0.7, 0.3))),
        "bizjet": 2,
        "fighter": 0,
        "light": 0,
        "turboprop": 2,
        "glider": 0,
    }[kind]
    tail = {
        "airliner": _pick(rng, ("conventional", "t"), p=(0.85, 0.15)),
        "bizjet": "t",
        "fighter": "twin",
        "light": _pick(rng, ("conventional", "t"), p=(0.7, 0.3)),
        "turboprop": "conventional",
        "glider": "t",
    }[kind]
    params = {
        "kind": kind,
        "fus_r": _u(rng, *ranges[0]),
        "span": _u(rng, *ranges[1]),
        "root_chord": _u(rng, *ranges[2]),
        "taper": _u(rng, *ranges[3]),
        "sweep": _u(rng, *ranges[4]),
        "dihedral": _u(rng, *ranges[5]),
        "wing_u": _u(rng, *ranges[6]),
        "wing_y": ranges[7],
        "engines": engines,
        "engine_mount": "rear" if kind == "bizjet" else ("wing" if engines else "none"),
        "tail": tail,
        "fin_h": _u(rng, 0.12, 0.2) if kind != "fighter" else _u(rng, 0.1, 0.14),
    }
    if kind == "turboprop":  # wing-mounted nacelles with propellers; high or low wing
        params.update(
            engine_mount="prop",
            wing_y=_pick(rng, (0.75, -0.6)),
            blades=int(rng.integers(3, 5)),
            tail=_pick(rng, ("conventional", "t"), p=(0.6, 0.4)),
        )
    return params


def _airfoil(le: Sequence[float], chord: float, thick: float, plane: str = "xy") -> np.ndarray:
    """[8, 3] lens-shaped airfoil ring from leading edge `le` running aft (-x), thickness in y
    or z."""
    s = np.array([0.0, 0.1, 0.3, 0.6, 1.0, 0.6, 0.3, 0.1])
    half = (
        thick
        * chord
        * np.sqrt(np.clip(s * (1 - s), 0, None))
        * 2
        * np.array([0, 1, 1, 1, 0, -1, -1, -1])
    )
    pts = np.tile(np.asarray(le, float), (8, 1))
    pts[:, 0] -= s * chord
    pts[:, 1 if plane == "xy" else 2] += half
    return pts


def _wing_pair(
    le: Sequence[float],
    span: float,
    root: float,
    taper: float,
    sweep: float,
    dihedral: float,
    thick: float,
) -> Parts:
    """Left and right wing panels lofted from a root airfoil at z=0 to tip airfoils at
    z = +-span/2."""
    le = np.asarray(le, float)
    half = span / 2
    tip_le = le + [-np.tan(np.radians(sweep)) * half, np.tan(np.radians(dihedral)) * half, 0.0]
    parts = []
    for sz in (1, -1):
        tip = tip_le + [0, 0, sz * half]
        parts.append(loft([_airfoil(le, root, thick), _airfoil(tip, root * taper, thick)]))
    return parts


def _fin(
    root_le: Sequence[float], height: float, chord: float, sweep: float, cant: float = 0.0
) -> trimesh.Trimesh:
    """A vertical fin from `root_le` up by `height`, swept back, tilted outward by `cant`
    (z per height)."""
    root_le = np.asarray(root_le, float)
    tip_le = root_le + [-np.tan(np.radians(sweep)) * height, height, cant * height]
    return loft([_airfoil(root_le, chord, 0.1, "xz"), _airfoil(tip_le, 0.6 * chord, 0.1, "xz")])


def _airplane(p: Params) -> Parts:
    r, kind = p["fus_r"], p["kind"]
    us = np.array([0.0, 0.015, 0.05, 0.12, 0.62, 0.85, 1.0])
    if kind == "fighter":
        fr, fy = [0.05, 0.25, 0.5, 0.85, 1.0, 0.9, 0.75], [0.0] * 7
    elif kind == "glider":  # a pod and a slender tail boom
        fr, fy = [0.1, 0.6, 0.9, 1.0, 0.42, 0.32, 0.25], [-0.1, -0.05, 0, 0, 0.25, 0.4, 0.55]
    else:
        fr, fy = [0.08, 0.5, 0.8, 1.0, 1.0, 0.6, 0.18], [-0.15, -0.1, -0.05, 0, 0, 0.3, 0.65]
    x_of = lambda u: 0.5 - u  # noqa: E731 - nose at +x
    parts: Parts = [
        loft(
            [
                ring([x_of(u), f_y * r, 0], [1, 0, 0], max(f * r, 1e-3), 16)
                for u, f, f_y in zip(us, fr, fy)
            ]
        )
    ]
    wing_le = [x_of(p["wing_u"]), p["wing_y"] * r, 0.0]
    thick = 0.05 if kind == "fighter" else 0.1
    parts += _wing_pair(
        wing_le, p["span"], p["root_chord"], p["taper"], p["sweep"], p["dihedral"], thick
    )
    # tail
    tail_top = 0.65 * r + 0.18 * r if kind != "fighter" else 0.5 * r
    fin_root = [x_of(0.84), tail_top, 0.0]
    fin_chord = 0.15 if kind != "fighter" else 0.14
    hs_span = 0.36 * p["span"] if kind != "fighter" else 0.5 * p["span"]
    if kind == "glider":
        hs_span = 0.16 * p["span"]
    if p["tail"] == "twin":
        parts += [
            _fin([x_of(0.8), 0.4 * r, sz * 0.7 * r], p["fin_h"], fin_chord, 40, sz * 0.35)
            for sz in (1, -1)
        ]
        if p["wing_u"] + p["root_chord"] < 0.8:  # a tailed fighter; otherwise a tailless delta
            parts += _wing_pair([x_of(0.86), 0.0, 0.0], hs_span, 0.12, 0.4, 40, -2, 0.05)
    else:
        parts.append(_fin(fin_root, p["fin_h"], fin_chord, 35))
        hs_y = tail_top + p["fin_h"] - 0.005 if p["tail"] == "t" else 0.55 * r
        hs_x = x_of(0.84) - np.tan(np.radians(35)) * p["fin_h"] if p["tail"] == "t" else x_of(0.86)
        parts += _wing_pair([hs_x, hs_y, 0.0], hs_span, 0.1, 0.5, p["sweep"] * 0.9, 3, 0.08)
    # engines
    if p["engine_mount"] == "wing":
        er, el = 0.5 * r + 0.005, 0.16
        fracs = (0.34,) if p["engines"] == 2 else (0.28, 0.55)
        for f in fracs:
            for sz in (1, -1):
                zc = sz * f * p["span"] / 2
                xle = wing_le[0] - np.tan(np.radians(p["sweep"])) * abs(zc)
                yw = wing_le[1] + np.tan(np.radians(p["dihedral"])) * abs(zc)
                parts.append(
                    frustum(
                        [xle + 0.09, yw - er - 0.012, zc],
                        [xle + 0.09 - el, yw - er - 0.012, zc],
                        er,
                        0.7 * er,
                        14,
                    )
                )
                parts.append(box([0.08, er + 0.014, 0.01], [xle - 0.02, yw - (er + 0.014) / 2, zc]))
    elif p["engine_mount"] == "rear":
        er = 0.55 * r
        for sz in (1, -1):
            zc = sz * (r + er + 0.012)
            parts.append(
                frustum([x_of(0.66), 0.45 * r, zc], [x_of(0.8), 0.45 * r, zc], er, 0.75 * er, 14)
            )
            parts.append(box([0.06, 0.015, er + 0.02], [x_of(0.74), 0.45 * r, sz * (r + er / 2)]))
    elif p["engine_mount"] == "prop":
        parts += _prop_nacelles(p, wing_le)
    if kind == "glider":  # a long, low canopy over the pod
        parts.append(ellipsoid([x_of(0.14), 0.6 * r, 0], [0.09, 0.5 * r, 0.7 * r]))
    if kind in ("fighter", "light"):  # cockpit canopy
        parts.append(
            ellipsoid(
                [x_of(0.18 if kind == "fighter" else 0.2), 0.7 * r, 0], [0.08, 0.55 * r, 0.6 * r]
            )
        )
    if kind == "light":  # propeller spinner and blades
        parts.append(frustum([0.5, 0, 0], [0.53, 0, 0], 0.35 * r, 0.02, 12))
        parts.append(box([0.008, 0.22, 0.025], [0.505, 0, 0]))
    return parts


def _propeller(hub: Sequence[float], radius: float, blades: int) -> Parts:
    """A spinner and `blades` flat blades turning about the x axis at `hub` (its front face)."""
    hub = np.asarray(hub, float)
    parts = [frustum(hub - [0.02, 0, 0], hub + [0.02, 0, 0], 0.2 * radius + 0.01, 0.01, 12)]
    blade = [box([0.006, radius, 0.22 * radius], hub + [0, radius / 2, 0])]
    for k in range(blades):
        parts += rotated(blade, 360.0 * k / blades + 20.0, [1, 0, 0], hub)
    return parts


def _prop_nacelles(p: Params, wing_le: Sequence[float]) -> Parts:
    """Turboprop nacelles on the wing leading edge, one per side, each with its propeller."""
    r, parts = p["fus_r"], []
    er, prop_r = 0.5 * r, 0.08 + 0.6 * r
    for sz in (1, -1):
        zc = sz * 0.32 * p["span"] / 2
        xle = wing_le[0] - np.tan(np.radians(p["sweep"])) * abs(zc)
        yw = wing_le[1] + np.tan(np.radians(p["dihedral"])) * abs(zc)
        front = xle + 0.1
        parts.append(frustum([front, yw, zc], [xle - 0.12, yw, zc], er, 0.5 * er, 14))
        parts += _propeller([front + 0.02, yw, zc], prop_r, p["blades"])
    return parts


# ----------------------------------------------------------------------------------------------
# Lamp: floor (straight or arched), desk (2-3 jointed arm segments), hanging (1 or 3 pendants),
# table (vase base); shade cone / cylinder / dome, open at its mouth.
# ----------------------------------------------------------------------------------------------


_LAMP_KINDS = {
    "base": (("floor", "desk", "hanging", "table"), (0.3, 0.3, 0.2, 0.2)),
    "wide": (
        ("floor", "desk", "hanging", "table", "tripod", "torchiere", "chandelier", "architect"),
        (0.14, 0.14, 0.14, 0.14, 0.11, 0.1, 0.11, 0.12),
    ),
}
# The wide set's lamps draw their common parameters as the base kind they resemble.
_LAMP_LIKE = {"tripod": "floor", "torchiere": "floor", "chandelier": "hanging", "architect": "desk"}


def _lamp_params(rng: np.random.Generator, variety: str = "base") -> Params:
    kinds, probs = _LAMP_KINDS[variety]
    kind = _pick(rng, kinds, p=probs)
    like = _LAMP_LIKE.get(kind, kind)
    n_seg = int(rng.integers(2, 4))
    params = {
        "kind": kind,
        "shade": _pick(rng, ("cone", "cylinder", "dome")),
        "shade_r": {
            "floor": _u(rng, 0.15, 0.25),
            "desk": _u(rng, 0.06, 0.1),
            "hanging": _u(rng, 0.12, 0.3),
            "table": _u(rng, 0.14, 0.22),
        }[like],
        "shade_h_ratio": _u(rng, 0.7, 1.3),
        "base_r": _u(rng, 0.08, 0.2),
        "height": _u(rng, 1.2, 1.7),
        "arched": bool(kind == "floor" and rng.random() < 0.3),
        "arm_segments": n_seg,
        "arm_lengths": [_u(rng, 0.25, 0.4) for _ in range(n_seg)],
        # absolute headings (degrees above +x): up, then forwards, then down towards the desk
        "arm_angles": [_u(rng, 55, 85), _u(rng, -15, 40), _u(rng, -60, -10)][:n_seg],
        "shade_tilt": _u(rng, 30, 80),
        "cord": _u(rng, 0.3, 0.9),
        "pendants": int(_pick(rng, (1, 3), p=(0.7, 0.3))),
        "vase_r": _u(rng, 0.06, 0.12),
        "vase_h": _u(rng, 0.2, 0.35),
    }
    if kind in _LAMP_LIKE:
        params.update(
            spread=_u(rng, 0.22, 0.38),
            arms=int(rng.integers(5, 9)),
            arm_r=_u(rng, 0.22, 0.4),
            candles=bool(rng.random() < 0.5),
            bowl=_pick(rng, ("cone", "dome")),
        )
    return params


def _shade(
    apex: Sequence[float], direction: Sequence[float], kind: str, radius: float, height: float
) -> trimesh.Trimesh:
    """A lamp shade from its top `apex` opening along `direction`; its mouth is left open."""
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    apex = np.asarray(apex, float)
    if kind == "dome":
        th = np.linspace(0.25, np.pi / 2, 7)
        rs, hs = radius * np.sin(th), height * (np.cos(th[0]) - np.cos(th)) / np.cos(th[0])
    elif kind == "cone":
        rs, hs = np.array([0.35 * radius, radius]), np.array([0.0, height])
    else:
        rs, hs = np.array([0.85 * radius, radius]), np.array([0.0, height])
    return loft(
        [ring(apex + h * direction, direction, rr, 20) for rr, h in zip(rs, hs)], cap_end=False
    )


def _lamp(p: Params) -> Parts:
    kind, sr = p["kind"], p["shade_r"]
    sh = sr * p["shade_h_ratio"]
    wide = {
        "tripod": _tripod_lamp,
        "torchiere": _torchiere,
        "chandelier": _chandelier,
        "architect": _architect_lamp,
    }
    if kind in wide:
        return wide[kind](p, sr, sh)
    parts: Parts = []
    if kind == "hanging":  # hangs from a ceiling canopy at y = 0
        n = p["pendants"]
        bar = 0.5 * sr * (n - 1) * 2.2
        parts.append(
            cylinder([0, -0.03, 0], [0, 0, 0], 0.07, 16)
            if n == 1
            else box([bar + 0.1, 0.03, 0.06], [0, -0.015, 0])
        )
        for k in range(n):
            x = 0.0 if n == 1 else -bar / 2 + bar * k / (n - 1)
            length = p["cord"] * (1.0 if k % 2 == 0 else 0.8)
            parts.append(cylinder([x, -0.03, 0], [x, -0.03 - length, 0], 0.006, 8))
            parts.append(_shade([x, -0.03 - length, 0], [0, -1, 0], p["shade"], sr, sh))
        return parts
    if kind == "table":
        vr, vh = p["vase_r"], p["vase_h"]
        prof = [0.6, 0.9, 1.0, 0.85, 0.45, 0.25]
        ys = np.linspace(0, vh, len(prof))
        parts.append(loft([ring([0, y, 0], [0, 1, 0], f * vr, 18) for y, f in zip(ys, prof)]))
        parts.append(cylinder([0, vh, 0], [0, vh + 0.15, 0], 0.01, 8))
        top = vh + 0.15 + 0.6 * sh
        parts.append(
            _shade(
                [0, top, 0], [0, -1, 0], "cylinder" if p["shade"] == "dome" else p["shade"], sr, sh
            )
        )
        return parts
    parts.append(
        cylinder(
            [0, 0, 0],
            [0, 0.03, 0],
            p["base_r"] if kind == "floor" else 0.6 * p["base_r"] + 0.03,
            24,
        )
    )
    if kind == "floor":
        h = p["height"]
        if not p["arched"]:
            parts.append(cylinder([0, 0.03, 0], [0, h, 0], 0.013, 10))
            parts.append(_shade([0, h + 0.6 * sh, 0], [0, -1, 0], p["shade"], sr, sh))
            return parts
        pts = [np.array([0.0, 0.03, 0.0]), np.array([0.0, 0.6 * h, 0.0])]
        for a in np.radians([20, 45, 70, 95]):  # the arch bends over towards +x
            pts.append(pts[-1] + 0.22 * h * np.array([np.sin(a), np.cos(a), 0.0]))
        parts += [cylinder(a, b, 0.012, 10) for a, b in zip(pts[:-1], pts[1:])]
        parts.append(_shade(pts[-1], [0, -1, 0], p["shade"], sr, sh))
        return parts
    # desk lamp: jointed arm segments in the x-y plane, shade at the end
    pt = np.array([0.0, 0.03, 0.0])
    for ln, heading in zip(p["arm_lengths"], p["arm_angles"]):
        nxt = pt + ln * np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading)), 0.0])
        parts += [cylinder(pt, nxt, 0.011, 10), ellipsoid(nxt, [0.02] * 3, 1)]
        pt = nxt
    tilt = np.radians(p["shade_tilt"])
    parts.append(
        _shade(
            pt,
            [np.cos(tilt), -np.sin(tilt), 0.0],
            "cone" if p["shade"] == "cylinder" else p["shade"],
            sr,
            sh,
        )
    )
    return parts


def _tripod_lamp(p: Params, sr: float, sh: float) -> Parts:
    """Three splayed legs meeting under a drum shade."""
    h, spread = p["height"], p["spread"]
    top = np.array([0.0, h - 0.3 * sh, 0.0])
    parts = [
        cylinder(
            [spread * np.cos(a), 0, spread * np.sin(a)],
            top + [0.02 * np.cos(a), 0, 0.02 * np.sin(a)],
            0.012,
            8,
        )
        for a in np.radians([90.0, 210.0, 330.0])
    ]
    parts.append(cylinder(top, top + [0, 0.1, 0], 0.01, 8))
    parts.append(_shade([0, h + 0.5 * sh, 0], [0, -1, 0], "cylinder", 1.1 * sr, sh))
    return parts


def _torchiere(p: Params, sr: float, sh: float) -> Parts:
    """An uplighter: a base, a tall pole and a bowl open at the top."""
    h = p["height"] + 0.15
    return [
        cylinder([0, 0, 0], [0, 0.03, 0], p["base_r"], 24),
        cylinder([0, 0.03, 0], [0, h, 0], 0.012, 10),
        _shade([0, h, 0], [0, 1, 0], p["bowl"], 1.2 * sr, 0.45 * sh),
    ]


def _chandelier(p: Params, sr: float, sh: float) -> Parts:
    """A ceiling canopy, a stem, a hub and a ring of curved arms holding candles or small shades."""
    hub_y = -0.03 - 0.6 * p["cord"]
    parts = [
        cylinder([0, -0.03, 0], [0, 0, 0], 0.07, 16),
        cylinder([0, -0.03, 0], [0, hub_y, 0], 0.008, 8),
        ellipsoid([0, hub_y - 0.03, 0], [0.05, 0.08, 0.05]),
    ]
    ra, cup_r = p["arm_r"], 0.035
    for a in np.radians(np.arange(p["arms"]) * 360.0 / p["arms"]):
        d = np.array([np.cos(a), 0.0, np.sin(a)])
        p0, p1 = np.array([0.0, hub_y - 0.04, 0.0]), ra * 0.6 * d + [0, hub_y - 0.08, 0]
        p2 = ra * d + [0, hub_y + 0.02, 0]
        parts += [
            cylinder(p0, p1, 0.007, 8),
            cylinder(p1, p2, 0.007, 8),
            cylinder(p2, p2 + [0, 0.02, 0], cup_r, 12),
        ]
        if p["candles"]:
            parts.append(cylinder(p2 + [0, 0.02, 0], p2 + [0, 0.1, 0], 0.01, 8))
        else:
            parts.append(_shade(p2 + [0, 0.14, 0], [0, -1, 0], "cone", 0.3 * sr + 0.03, 0.12))
    return parts


def _architect_lamp(p: Params, sr: float, sh: float) -> Parts:
    """A balanced-arm desk lamp: two hinged arms of paired rods, a cone shade at the end."""
    parts = [
        cylinder([0, 0, 0], [0, 0.03, 0], 0.6 * p["base_r"] + 0.03, 24),
        cylinder([0, 0.03, 0], [0, 0.08, 0], 0.015, 10),
    ]
    pt = np.array([0.0, 0.08, 0.0])
    for ln, heading in zip(p["arm_lengths"][:2], [p["arm_angles"][0], p["arm_angles"][1] - 10.0]):
        nxt = pt + ln * np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading)), 0.0])
        parts += [cylinder(pt + [0, 0, dz], nxt + [0, 0, dz], 0.006, 8) for dz in (-0.014, 0.014)]
        parts.append(cylinder(nxt - [0, 0, 0.025], nxt + [0, 0, 0.025], 0.014, 10))  # the hinge
        pt = nxt
    tilt = np.radians(p["shade_tilt"])
    parts.append(_shade(pt, [np.cos(tilt), -np.sin(tilt), 0.0], "cone", 1.2 * sr, 1.1 * sh))
    return parts


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------

Sampler = Callable[[np.random.Generator, str], Params]
_GENERATORS: dict[str, tuple[Sampler, Callable[[Params], Parts]]] = {
    "airplane": (_airplane_params, _airplane),
    "cabinet": (_cabinet_params, _cabinet),
    "car": (_car_params, _car),
    "chair": (_chair_params, _chair),
    "lamp": (_lamp_params, _lamp),
    "sofa": (_sofa_params, _sofa),
    "table": (_table_params, _table),
    "watercraft": (_watercraft_params, _watercraft),
}


def _check(category: str, variety: str = "base") -> None:
    if category not in _GENERATORS:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    if variety not in VARIETIES:
        raise ValueError(f"unknown variety {variety!r}; expected one of {VARIETIES}")


def sample_params(category: str, rng: np.random.Generator, variety: str = "base") -> Params:
    """Draw the shape parameters of one `category` model (a JSON-serialisable dict).

    `variety` picks the generator set (`VARIETIES`): "base" is the embedded benchmark's,
    "wide" adds sub-types (see the module docstring). "base" draws never change.
    """
    _check(category, variety)
    return _GENERATORS[category][0](rng, variety)


def build_mesh(category: str, params: Params) -> trimesh.Trimesh:
    """The normalised mesh of `params` (from `sample_params`), with them in `mesh.metadata`."""
    _check(category)
    mesh = trimesh.util.concatenate(_GENERATORS[category][1](params))
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    mesh = normalize(mesh)
    mesh.metadata.update(category=category, params=params)
    return mesh


def subtype(category: str, params: Params) -> str:
    """A short name for what `params` builds, e.g. "glider", "pickup", "dining, round pedestal"."""
    _check(category)
    if category == "sofa":
        return f"{params['n_seats']}-seat"
    if category == "cabinet":
        return params["front"]
    if category == "car":
        return params["body"]
    if category == "table":
        return f"{params['kind']}, {params['top']} {params['support']}"
    if category == "chair" and "kind" not in params:  # the base set's chairs are framed chairs
        return {"four": "four-leg", "three": "three-leg", "star": "swivel"}[params["legs"]]
    return params["kind"]


def make_mesh(category: str, rng: np.random.Generator, variety: str = "base") -> trimesh.Trimesh:
    """A random ShapeNet-like mesh of `category`: +y up, nose/front at +x, inside [-0.5, 0.5]^3."""
    return build_mesh(category, sample_params(category, rng, variety))


def sample_complete(
    mesh: trimesh.Trimesh, n: int = N_COMPLETE, rng: np.random.Generator | int | None = None
) -> np.ndarray:
    """Sample the ground truth: `n` points uniform on the surface (area-weighted),
    [n, 3] float32."""
    if n <= 0:
        raise ValueError(f"n must be a positive number of points, got {n}")
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
    return np.asarray(points, dtype=np.float32)


def make_model(
    category: str, seed: int | Sequence[int], n: int = N_COMPLETE, variety: str = "base"
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A (mesh, complete [n, 3] float32) pair, deterministic by `seed` (an int or a list of
    ints)."""
    rng = np.random.default_rng(seed)
    mesh = make_mesh(category, rng, variety)
    return mesh, sample_complete(mesh, n, rng)
