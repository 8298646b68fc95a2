"""Car: a lofted body whose side profile (hood, windscreen, roof, rear) sets sedan / hatchback / SUV
/ van / sports; the cabin narrows above the belt line; four wheels.
"""

from __future__ import annotations

import numpy as np

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    box_span,
    cylinder,
    loft,
    pick,
    uniform,
)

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


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One car model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    bodies, probs = _CAR_BODIES[variety]
    body = pick(rng, bodies, p=probs)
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
        "width": uniform(rng, 0.38, 0.46),
        "roof_h": uniform(rng, *roof[body]),
        "belt_h": uniform(rng, *belt[body]),
        "clearance": uniform(rng, 0.06, 0.09) if tall else uniform(rng, 0.03, 0.05),
        "wheel_r": uniform(rng, 0.075, 0.095) if tall else uniform(rng, 0.062, 0.08),
        "cabin_narrow": uniform(rng, 0.78, 0.9),
        "nose_drop": uniform(rng, 0.02, 0.06),
        "spoiler": bool(body in ("sedan", "sports") and rng.random() < 0.3),
        "roof_rack": bool(tall and rng.random() < 0.35),
    }


def build(p: Params) -> Parts:
    """The parts of the car that `p` describes (un-normalised, +y up)."""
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return p["body"]
