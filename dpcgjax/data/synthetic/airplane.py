"""Airplane: lofted fuselage, swept tapered wings with dihedral, tail (conventional / T / twin),
engines (none, 2 or 4 under the wings, 2 at the rear), canopy or propeller per type.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    ellipsoid,
    frustum,
    loft,
    pick,
    ring,
    rotated,
    uniform,
)

_AIRPLANE_KINDS = {
    "base": (("airliner", "bizjet", "fighter", "light"), (0.4, 0.2, 0.2, 0.2)),
    "wide": (
        ("airliner", "bizjet", "fighter", "light", "turboprop", "glider"),
        (0.26, 0.12, 0.14, 0.16, 0.16, 0.16),
    ),
}


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One airplane model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    kinds, probs = _AIRPLANE_KINDS[variety]
    kind = pick(rng, kinds, p=probs)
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
        "airliner": int(pick(rng, (2, 4), p=(0.7, 0.3))),
        "bizjet": 2,
        "fighter": 0,
        "light": 0,
        "turboprop": 2,
        "glider": 0,
    }[kind]
    tail = {
        "airliner": pick(rng, ("conventional", "t"), p=(0.85, 0.15)),
        "bizjet": "t",
        "fighter": "twin",
        "light": pick(rng, ("conventional", "t"), p=(0.7, 0.3)),
        "turboprop": "conventional",
        "glider": "t",
    }[kind]
    params = {
        "kind": kind,
        "fus_r": uniform(rng, *ranges[0]),
        "span": uniform(rng, *ranges[1]),
        "root_chord": uniform(rng, *ranges[2]),
        "taper": uniform(rng, *ranges[3]),
        "sweep": uniform(rng, *ranges[4]),
        "dihedral": uniform(rng, *ranges[5]),
        "wing_u": uniform(rng, *ranges[6]),
        "wing_y": ranges[7],
        "engines": engines,
        "engine_mount": "rear" if kind == "bizjet" else ("wing" if engines else "none"),
        "tail": tail,
        "fin_h": uniform(rng, 0.12, 0.2) if kind != "fighter" else uniform(rng, 0.1, 0.14),
    }
    if kind == "turboprop":  # wing-mounted nacelles with propellers; high or low wing
        params.update(
            engine_mount="prop",
            wing_y=pick(rng, (0.75, -0.6)),
            blades=int(rng.integers(3, 5)),
            tail=pick(rng, ("conventional", "t"), p=(0.6, 0.4)),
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


def build(p: Params) -> Parts:
    """The parts of the airplane that `p` describes (un-normalised, +y up)."""
    r, kind = p["fus_r"], p["kind"]
    us = np.array([0.0, 0.015, 0.05, 0.12, 0.62, 0.85, 1.0])
    if kind == "fighter":
        fr, fy = [0.05, 0.25, 0.5, 0.85, 1.0, 0.9, 0.75], [0.0] * 7
    elif kind == "glider":  # a pod and a slender tail boom
        fr, fy = [0.1, 0.6, 0.9, 1.0, 0.42, 0.32, 0.25], [-0.1, -0.05, 0, 0, 0.25, 0.4, 0.55]
    else:
        fr, fy = [0.08, 0.5, 0.8, 1.0, 1.0, 0.6, 0.18], [-0.15, -0.1, -0.05, 0, 0, 0.3, 0.65]
    x_of = lambda u: 0.5 - u  # nose at +x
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return p["kind"]
