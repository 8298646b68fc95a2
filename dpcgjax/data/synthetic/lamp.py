"""Lamp: floor (straight or arched), desk (2-3 jointed arm segments), hanging (1 or 3 pendants),
table (vase base); shade cone / cylinder / dome, open at its mouth.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    cylinder,
    ellipsoid,
    loft,
    pick,
    ring,
    uniform,
)

_LAMP_KINDS = {
    "base": (("floor", "desk", "hanging", "table"), (0.3, 0.3, 0.2, 0.2)),
    "wide": (
        ("floor", "desk", "hanging", "table", "tripod", "torchiere", "chandelier", "architect"),
        (0.14, 0.14, 0.14, 0.14, 0.11, 0.1, 0.11, 0.12),
    ),
}
# The wide set's lamps draw their common parameters as the base kind they resemble.
_LAMP_LIKE = {"tripod": "floor", "torchiere": "floor", "chandelier": "hanging", "architect": "desk"}


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One lamp model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    kinds, probs = _LAMP_KINDS[variety]
    kind = pick(rng, kinds, p=probs)
    like = _LAMP_LIKE.get(kind, kind)
    n_seg = int(rng.integers(2, 4))
    params = {
        "kind": kind,
        "shade": pick(rng, ("cone", "cylinder", "dome")),
        "shade_r": {
            "floor": uniform(rng, 0.15, 0.25),
            "desk": uniform(rng, 0.06, 0.1),
            "hanging": uniform(rng, 0.12, 0.3),
            "table": uniform(rng, 0.14, 0.22),
        }[like],
        "shade_h_ratio": uniform(rng, 0.7, 1.3),
        "base_r": uniform(rng, 0.08, 0.2),
        "height": uniform(rng, 1.2, 1.7),
        "arched": bool(kind == "floor" and rng.random() < 0.3),
        "arm_segments": n_seg,
        "arm_lengths": [uniform(rng, 0.25, 0.4) for _ in range(n_seg)],
        # absolute headings (degrees above +x): up, then forwards, then down towards the desk
        "arm_angles": [uniform(rng, 55, 85), uniform(rng, -15, 40), uniform(rng, -60, -10)][:n_seg],
        "shade_tilt": uniform(rng, 30, 80),
        "cord": uniform(rng, 0.3, 0.9),
        "pendants": int(pick(rng, (1, 3), p=(0.7, 0.3))),
        "vase_r": uniform(rng, 0.06, 0.12),
        "vase_h": uniform(rng, 0.2, 0.35),
    }
    if kind in _LAMP_LIKE:
        params.update(
            spread=uniform(rng, 0.22, 0.38),
            arms=int(rng.integers(5, 9)),
            arm_r=uniform(rng, 0.22, 0.4),
            candles=bool(rng.random() < 0.5),
            bowl=pick(rng, ("cone", "dome")),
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


def build(p: Params) -> Parts:
    """The parts of the lamp that `p` describes (un-normalised, +y up)."""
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return p["kind"]
