"""Watercraft: lofted hull (V or round bilge, transom or pointed stern); motorboat cabin, sailboat
mast and sails, ship superstructure and funnels, or a bare canoe.
"""

from __future__ import annotations

import numpy as np

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    box_span,
    cylinder,
    frustum,
    loft,
    pick,
    prism,
    uniform,
)

_WATERCRAFT_KINDS = {
    "base": (("motorboat", "sailboat", "ship", "canoe"), (0.32, 0.3, 0.28, 0.1)),
    "wide": (
        ("motorboat", "sailboat", "ship", "canoe", "rowboat", "yacht", "speedboat"),
        (0.16, 0.14, 0.16, 0.1, 0.14, 0.14, 0.16),
    ),
}


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One watercraft model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    kinds, probs = _WATERCRAFT_KINDS[variety]
    kind = pick(rng, kinds, p=probs)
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
        "beam": uniform(rng, *beam),
        "depth": uniform(rng, *depth),
        "sheer": uniform(rng, 0.02, 0.07),
        "hull": pick(rng, ("v", "round")),
        "bow_len": uniform(rng, 0.3, 0.5),
        "transom": uniform(rng, 0.6, 0.9)
        if kind in ("motorboat", "ship")
        else (uniform(rng, 0.4, 0.75) if kind == "sailboat" else 0.03),
        "cabin_len": uniform(rng, 0.22, 0.38),
        "cabin_h": uniform(rng, 0.1, 0.16),
        "mast_h": uniform(rng, 0.8, 1.2),
        "jib": bool(rng.random() < 0.7),
        "decks": int(rng.integers(1, 4)),
        "funnels": int(rng.integers(1, 3)),
    }
    if kind in ("rowboat", "yacht", "speedboat"):  # the wide set's kinds; their transoms differ
        params.update(
            transom={
                "rowboat": uniform(rng, 0.45, 0.7),
                "yacht": uniform(rng, 0.45, 0.8),
                "speedboat": uniform(rng, 0.75, 0.95),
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


def build(p: Params) -> Parts:
    """The parts of the watercraft that `p` describes (un-normalised, +y up)."""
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return p["kind"]
