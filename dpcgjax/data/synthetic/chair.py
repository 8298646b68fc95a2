"""Chair: seat, legs (4 / 3 / 5-star swivel), back (solid / vertical / horizontal slats), arms."""

from __future__ import annotations

import numpy as np
import trimesh

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    box_span,
    capsule,
    cylinder,
    ellipsoid,
    leg,
    pick,
    rotated,
    uniform,
)
from dpcgjax.data.synthetic.sofa import build as build_sofa


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One chair model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    if variety == "wide":
        kind = pick(rng, ("dining", "office", "armchair", "stool"), p=(0.35, 0.25, 0.2, 0.2))
        if kind != "dining":
            return {
                "office": _office_chair_params,
                "armchair": _armchair_params,
                "stool": _stool_params,
            }[kind](rng)
        return {
            "kind": kind,
            **_frame_chair_params(rng, pick(rng, ("four", "three"), p=(0.85, 0.15))),
        }
    return _frame_chair_params(rng, pick(rng, ("four", "three", "star"), p=(0.6, 0.12, 0.28)))


def _frame_chair_params(rng: np.random.Generator, legs: str) -> Params:
    """A framed chair (the base set's only chair): seat, `legs`, a back, maybe arms."""
    return {
        "legs": legs,
        "n_legs": {"four": 4, "three": 3, "star": 5}[legs],
        "leg_shape": "round" if legs == "star" else pick(rng, ("round", "square", "tapered")),
        "leg_r": uniform(rng, 0.015, 0.028),
        "seat_w": uniform(rng, 0.42, 0.56),
        "seat_d": uniform(rng, 0.40, 0.50),
        "seat_h": uniform(rng, 0.40, 0.50),
        "seat_t": uniform(rng, 0.03, 0.08),
        "round_seat": bool(rng.random() < (0.7 if legs == "three" else 0.08)),
        "back": pick(rng, ("solid", "slats_v", "slats_h"), p=(0.55, 0.25, 0.2)),
        "n_slats": int(rng.integers(2, 6)),
        "back_h": uniform(rng, 0.30, 0.55),
        "back_t": uniform(rng, 0.02, 0.05),
        "back_tilt": uniform(rng, 0.0, 18.0),
        "arms": bool(rng.random() < (0.6 if legs == "star" else 0.3)),
        "arm_h": uniform(rng, 0.17, 0.26),
        "stretchers": bool(legs == "four" and rng.random() < 0.35),
    }


def build(p: Params) -> Parts:
    """The parts of the chair that `p` describes (un-normalised, +y up)."""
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
        parts += [leg([x, 0, z], [x, under, z], r, p["leg_shape"]) for x, z in corners]
        if p["stretchers"]:
            parts += [
                cylinder([ix, 0.15, sz * iz], [-ix, 0.15, sz * iz], 0.6 * r, 8) for sz in (1, -1)
            ]
    elif p["legs"] == "three":
        rad = 0.42 * min(w, d)
        for a in np.radians([0.0, 120.0, 240.0]):
            top = [rad * np.cos(a), under, rad * np.sin(a)]
            parts.append(leg([1.25 * top[0], 0, 1.25 * top[2]], top, r, p["leg_shape"]))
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
        "seat_w": uniform(rng, 0.46, 0.56),
        "seat_d": uniform(rng, 0.42, 0.5),
        "seat_h": uniform(rng, 0.44, 0.54),
        "seat_t": uniform(rng, 0.06, 0.1),
        "back_h": uniform(rng, 0.45, 0.75),
        "back_w": uniform(rng, 0.8, 1.0),
        "back_gap": uniform(rng, 0.05, 0.12),
        "back_tilt": uniform(rng, 5.0, 20.0),
        "arms": bool(rng.random() < 0.75),
        "arm_h": uniform(rng, 0.18, 0.26),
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
    arm = pick(rng, ("box", "rolled", "slim"), p=(0.45, 0.35, 0.2))
    return {
        "kind": "armchair",
        "n_seats": 1,
        "seat_w": uniform(rng, 0.48, 0.6),
        "depth": uniform(rng, 0.72, 0.9),
        "seat_h": uniform(rng, 0.38, 0.46),
        "cushion_t": uniform(rng, 0.08, 0.14),
        "base": pick(rng, ("legs", "plinth"), p=(0.7, 0.3)),
        "leg_h": uniform(rng, 0.06, 0.16),
        "arm": arm,
        "arm_h": uniform(rng, 0.55, 0.68),
        "arm_w": uniform(rng, 0.05, 0.08) if arm == "slim" else uniform(rng, 0.1, 0.18),
        "back_h": uniform(rng, 0.8, 1.1),
        "back_t": uniform(rng, 0.12, 0.2),
        "back_cushions": bool(rng.random() < 0.5),
        "chaise": False,
        "chaise_len": 0.0,
        "wings": bool(rng.random() < 0.4),
    }


def _armchair(p: Params) -> Parts:
    parts = build_sofa(p)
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
    support = pick(rng, ("legs", "pedestal"), p=(0.7, 0.3))
    return {
        "kind": "stool",
        "round_seat": bool(rng.random() < 0.7),
        "seat_r": uniform(rng, 0.15, 0.22),
        "seat_t": uniform(rng, 0.03, 0.07),
        "height": uniform(rng, 0.62, 0.8) if bar else uniform(rng, 0.4, 0.5),
        "support": support,
        "n_legs": int(pick(rng, (3, 4))),
        "splay": uniform(rng, 1.05, 1.4),
        "leg_r": uniform(rng, 0.012, 0.022),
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    if "kind" not in p:  # the base set's chairs are framed chairs
        return {"four": "four-leg", "three": "three-leg", "star": "swivel"}[p["legs"]]
    return p["kind"]
