"""Cabinet: body, front of drawers / doors / both / open shelves, plinth or legs, optional top."""

from __future__ import annotations

import numpy as np

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    box_span,
    ellipsoid,
    frustum,
    pick,
    uniform,
)


def sample(rng: np.random.Generator, variety: str = "base") -> Params:
    """One cabinet model's parameters, a JSON-serialisable dict (`variety`: "base" or "wide")."""
    del variety  # one kind of cabinet serves both varieties
    width, height = uniform(rng, 0.4, 1.2), uniform(rng, 0.4, 1.8)
    return {
        "width": width,
        "height": height,
        "depth": uniform(rng, 0.35, 0.6),
        "base": pick(rng, ("plinth", "legs", "none"), p=(0.45, 0.35, 0.2)),
        "base_h": uniform(rng, 0.05, 0.18),
        "front": pick(rng, ("drawers", "doors", "mixed", "open"), p=(0.3, 0.35, 0.2, 0.15)),
        "drawer_rows": int(rng.integers(2, 7)),
        "columns": 2 if width > 0.8 else 1,
        "door_rows": 2 if height > 1.2 and rng.random() < 0.5 else 1,
        "handle": pick(rng, ("bar", "knob")),
        "top_slab": bool(rng.random() < 0.4),
        "n_shelves": int(rng.integers(2, 6)),
    }


def panel_grid(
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


def build(p: Params) -> Parts:
    """The parts of the cabinet that `p` describes (un-normalised, +y up)."""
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
            parts += panel_grid(d / 2, b, b + h, w, p["drawer_rows"], cols, p["handle"], door=False)
        elif p["front"] == "doors":
            parts += panel_grid(
                d / 2, b, b + h, w, p["door_rows"], cols if w > 0.5 else 1, p["handle"], door=True
            )
        else:  # a row of drawers over doors
            split = b + h - min(0.22, 0.3 * h)
            parts += panel_grid(d / 2, split, b + h, w, 1, cols, p["handle"], door=False)
            parts += panel_grid(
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


def subtype(p: Params) -> str:
    """A short name for what `p` builds."""
    return p["front"]
