"""Sofa: frame, seat cushions (1-4), back, arms (box / rolled / slim / none), legs or plinth."""

from __future__ import annotations

import numpy as np

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box_span,
    cylinder,
    frustum,
    pick,
    rotated,
    uniform,
)


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One sofa model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    del variety  # one kind of sofa serves both varieties
    arm = pick(rng, ("box", "rolled", "slim", "none"), p=(0.4, 0.25, 0.25, 0.1))
    n_seats = int(pick(rng, (1, 2, 3, 4), p=(0.1, 0.35, 0.4, 0.15)))
    return {
        "n_seats": n_seats,
        "seat_w": uniform(rng, 0.5, 0.65),
        "depth": uniform(rng, 0.78, 1.0),
        "seat_h": uniform(rng, 0.38, 0.48),
        "cushion_t": uniform(rng, 0.09, 0.15),
        "base": pick(rng, ("legs", "plinth")),
        "leg_h": uniform(rng, 0.06, 0.16),
        "arm": arm,
        "arm_h": uniform(rng, 0.55, 0.70),
        "arm_w": uniform(rng, 0.05, 0.08)
        if arm == "slim"
        else (0.0 if arm == "none" else uniform(rng, 0.12, 0.22)),
        "back_h": uniform(rng, 0.72, 0.98),
        "back_t": uniform(rng, 0.14, 0.24),
        "back_cushions": bool(rng.random() < 0.5),
        "chaise": bool(n_seats >= 2 and rng.random() < 0.2),
        "chaise_len": uniform(rng, 0.45, 0.7),
    }


def build(p: Params) -> Parts:
    """The parts of the sofa that `p` describes (un-normalised, +y up)."""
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return f"{p['n_seats']}-seat"
