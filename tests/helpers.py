"""Shared test inputs (shape-like point clouds of known geometry) and the exact EMD reference.

`benchmarks.bench_losses` times EMD on the same pairs that `tests/losses` checks it on.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

SHAPES = ("sphere", "torus", "box")


def sample_surface(shape: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform by area on a unit-sized surface -> [n, 3] float64."""
    if shape == "sphere":
        v = rng.normal(size=(n, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    if shape == "torus":
        big, small = 0.7, 0.3
        u, v = rng.uniform(0, 2 * np.pi, (2, 4 * n))
        # The area element is proportional to R + r cos v: rejection makes the sample uniform.
        keep = rng.uniform(0, big + small, 4 * n) < big + small * np.cos(v)
        u, v = u[keep][:n], v[keep][:n]
        ring = big + small * np.cos(v)
        return np.stack([ring * np.cos(u), ring * np.sin(u), small * np.sin(v)], axis=1)
    if shape == "box":
        half = np.array([0.9, 0.6, 0.4])
        areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
        axis = rng.choice(3, size=n, p=areas / areas.sum())
        pts = rng.uniform(-1, 1, size=(n, 3)) * half
        pts[np.arange(n), axis] = rng.choice([-1.0, 1.0], size=n) * half[axis]
        return pts
    raise ValueError(f"unknown shape {shape!r}; choose one of {SHAPES}")


def surface_pair(
    shape: str, n: int, kind: str, seed: int = 0, shift: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Two independent n-point samples of one surface -> x, y: [n, 3] float32.

    kind "near": y is the same surface with noise 0.01; "far": y is scaled by 0.9, shifted by
    shift * (1, 0.5, 0) and has noise 0.02 (the two regimes EMD solvers are checked in).
    """
    if kind not in ("near", "far"):
        raise ValueError(f"kind must be 'near' or 'far', got {kind!r}")
    rng = np.random.default_rng(seed)
    x = sample_surface(shape, n, rng)
    y = sample_surface(shape, n, rng)
    if kind == "near":
        y = y + 0.01 * rng.normal(size=y.shape)
    else:
        y = 0.9 * y + shift * np.array([1.0, 0.5, 0.0]) + 0.02 * rng.normal(size=y.shape)
    return x.astype(np.float32), y.astype(np.float32)


def lsa_emd(x: np.ndarray, y: np.ndarray) -> float:
    """Independent reference for eq. 7: scipy's LSA on the float64 distances of one pair."""
    cost = cdist(np.asarray(x, np.float64), np.asarray(y, np.float64))
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].mean())
