"""Clouds with repeated points: duplicates merged into weighted points, and the transportation
problem between the distinct points solved exactly.

With x's distinct points u (counts a_u) and y's distinct points v (counts b_v), eq. 7 is

    EMD = 1/N min_T sum_uv T_uv C_uv,   T >= 0, T 1 = a, T^T 1 = b

(copies of one point are interchangeable, so any permutation maps to such a T and back). With
integer counts the optimal vertex T is integral, and expanding it copy by copy gives a
permutation of the N points whose mean cost is the optimum: the upper bound. The lower bound
is the double c-transform (f, g) of the solver's column potential, a feasible dual over all
pairs: (a.f + b.g) / N.

The network simplex (POT's `ot.emd`, C++) solves the merged problem in 0.02 s at 256 x 256
and in about 2 s at 2048 x 2048 or 16 x 16384; scipy's HiGHS took 0.6 s at 256 x 256, 44 s at
1024 x 1024 and 59-103 s at 16 x 16384 (2 shared cores, 2026-12-21). The auction on the
expanded clouds is the wrong tool here: every point's nearest candidates are copies of one
point.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial.distance import cdist

from dpcgjax.losses.emd.bounds import Bracket

MERGED_MAX = 1 << 22  # most distinct-point pairs (u * v) the merged problem is solved with
SIMPLEX_ITERS = 100_000_000  # the network simplex's iteration cap (POT's default is 1e5)


class Merged(NamedTuple):
    """The distinct points of one cloud: points [U, 3], inverse [N] (the distinct point of
    each input point), counts [U] int64."""

    points: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray


def merge(points: np.ndarray) -> Merged:
    """The distinct points of points [N, 3] (exact duplicates only) with their counts."""
    uniq, inverse, counts = np.unique(
        np.asarray(points), axis=0, return_inverse=True, return_counts=True
    )
    return Merged(uniq, inverse.reshape(-1).astype(np.int64), counts.astype(np.int64))


def worth_merging(mx: Merged, my: Merged, n: int, limit: int = MERGED_MAX) -> bool:
    """True when either cloud repeats points and the merged problem has at most `limit`
    distinct pairs."""
    u, v = len(mx.counts), len(my.counts)
    return (u < n or v < n) and u * v <= limit


def expand(mass: np.ndarray, inv_x: np.ndarray, inv_y: np.ndarray) -> np.ndarray:
    """The permutation [N] (perm[i]: the y matched to x_i) of an integral plan mass [U, V]
    between distinct points, copy by copy: the k-th unit of T_uv goes from the k-th unused
    copy of u to the k-th unused copy of v."""
    p, q = np.nonzero(mass)
    m = mass[p, q]
    xs, ys = np.argsort(inv_x, kind="stable"), np.argsort(inv_y, kind="stable")
    start_x = np.cumsum(m) - m  # entries in (u, v) order fill x's copies grouped by u
    by_col = np.lexsort((p, q))  # and in (v, u) order y's copies grouped by v
    start_y = np.empty_like(m)
    start_y[by_col] = np.cumsum(m[by_col]) - m[by_col]
    offset = np.arange(int(m.sum())) - np.repeat(start_x, m)
    perm = np.empty(len(inv_x), np.int64)
    perm[xs[np.repeat(start_x, m) + offset]] = ys[np.repeat(start_y, m) + offset]
    return perm


def merged_bracket(x: np.ndarray, y: np.ndarray, mx: Merged, my: Merged) -> Bracket | None:
    """The exact EMD of x, y: [N, 3] through their merged points (`merge`) as a `Bracket`
    (price: the column potential -g of each y, rounds: 1); None if the network simplex
    stopped at its iteration cap."""
    import ot  # the network simplex; imported here, where duplicates call for it

    cost = cdist(mx.points.astype(np.float64), my.points.astype(np.float64))
    a, b = mx.counts.astype(np.float64), my.counts.astype(np.float64)
    plan, log = ot.emd(a, b, cost, numItermax=SIMPLEX_ITERS, log=True)
    mass = np.rint(plan).astype(np.int64)
    if log["warning"] is not None or not (
        np.array_equal(mass.sum(1), mx.counts) and np.array_equal(mass.sum(0), my.counts)
    ):
        return None
    perm = expand(mass, mx.inverse, my.inverse)
    f = (cost - np.asarray(log["v"], np.float64)[None, :]).min(axis=1)
    g = (cost - f[:, None]).min(axis=0)
    n = len(perm)
    lower = float((a @ f + b @ g) / n)
    x64, y64 = np.asarray(x, np.float64), np.asarray(y, np.float64)
    upper = float(np.linalg.norm(x64 - y64[perm], axis=1).mean())
    return Bracket(min(lower, upper), upper, perm, -g[my.inverse], 1)
