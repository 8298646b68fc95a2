"""Table: rectangular or round top; four legs / pedestal / trestle; optional apron and shelf."""

from __future__ import annotations

import numpy as np
import trimesh

from dpcgjax.data.synthetic.cabinet import panel_grid
from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    box_span,
    capsule,
    cylinder,
    frustum,
    leg,
    pick,
    uniform,
)


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One table model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    if variety == "wide":
        kind = pick(rng, ("coffee", "dining", "bar", "desk"), p=(0.25, 0.45, 0.1, 0.2))
        top = (
            "rect" if kind == "desk" else pick(rng, ("rect", "round", "oval"), p=(0.55, 0.3, 0.15))
        )
        supports = ("legs", "pedestal", "trestle", "splayed")
        support_p = {
            "rect": (0.4, 0.15, 0.2, 0.25),
            "round": (0.35, 0.45, 0.0, 0.2),
            "oval": (0.4, 0.3, 0.0, 0.3),
        }[top]
        support = "desk" if kind == "desk" else pick(rng, supports, p=support_p)
    else:
        kind = pick(rng, ("coffee", "dining", "bar"), p=(0.25, 0.6, 0.15))
        top = pick(rng, ("rect", "round"), p=(0.7, 0.3))
        support_p = (0.55, 0.25, 0.2) if top == "rect" else (0.5, 0.5, 0.0)
        support = pick(rng, ("legs", "pedestal", "trestle"), p=support_p)
    length = uniform(rng, 0.8, 1.8) if kind != "bar" else uniform(rng, 0.6, 1.0)
    params = {
        "kind": kind,
        "top": top,
        "support": support,
        "height": {
            "coffee": uniform(rng, 0.35, 0.5),
            "dining": uniform(rng, 0.68, 0.78),
            "bar": uniform(rng, 0.95, 1.1),
        }[kind if kind != "desk" else "dining"],
        "length": length,
        "width": length * uniform(rng, 0.45, 1.0),
        "top_t": uniform(rng, 0.02, 0.06),
        "leg_shape": pick(rng, ("round", "square", "tapered")),
        "leg_r": uniform(rng, 0.02, 0.045),
        "apron": bool(support == "legs" and rng.random() < 0.5),
        "shelf": bool(support in ("legs", "trestle") and rng.random() < 0.3),
        "pedestal_foot": pick(rng, ("disk", "cross")),
    }
    if kind == "desk":  # a writing desk: shallow, a drawer pedestal at one end
        params.update(
            length=uniform(rng, 1.0, 1.6),
            width=uniform(rng, 0.5, 0.75),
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
            fronts = panel_grid(0.0, 0.02, under - 0.02, pw, p["drawers"], 1, "bar", door=False)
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


def build(p: Params) -> Parts:
    """The parts of the table that `p` describes (un-normalised, +y up)."""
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
        parts += [leg([x, 0, z], [x, under, z], r, p["leg_shape"]) for x, z in corners]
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return f"{p['kind']}, {p['top']} {p['support']}"
