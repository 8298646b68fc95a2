"""Mesh primitives and parameter draws shared by the category generators.

Points are (x, y, z) with +y up. Parameters are plain Python values, so a model's params are
JSON-serialisable.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import trimesh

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


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """One draw from U(lo, hi) as a plain float."""
    return float(rng.uniform(lo, hi))


def pick(rng: np.random.Generator, options: Sequence[Any], p: Sequence[float] | None = None) -> Any:
    """One of `options` (with probabilities `p`), drawn by index so tuples work."""
    return options[int(rng.choice(len(options), p=p))]


def leg(p0: Sequence[float], p1: Sequence[float], radius: float, shape: str) -> trimesh.Trimesh:
    """A furniture leg from floor point `p0` up to `p1`: round, square or tapered (thin at p0)."""
    if shape == "square":
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        return box([2 * radius, abs(p1[1] - p0[1]), 2 * radius], (p0 + p1) / 2)
    if shape == "tapered":
        return frustum(p0, p1, 0.5 * radius, radius, sections=12)
    return cylinder(p0, p1, radius, sections=12)
