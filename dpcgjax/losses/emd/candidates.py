"""Candidate edges of the certified solver and the padded graph the auction reads.

The first edges of a pair come from an exact matching of subsamples (`matched_candidates`)
or the coarse Sinkhorn's destinations (`guide_candidates`), plus the rank matchings along the
principal axes, which guarantee a perfect matching. The graph is held on the host as a padded
row view (`padded_graph`, widened by `add_edges`) and on the device in two tables (`tiers`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from dpcgjax.losses.emd.options import GuideOptions
from dpcgjax.losses.emd.sparse import candidate_sets, padded_view, rank_within, unique_edges


def padded_width(degree: int) -> int:
    """The padded graph width for a largest degree: the smallest multiple of 16 at or above
    16 * 2^(j/4) for some j that covers it. Each width compiles the jitted kernels anew, and
    these quarter-octave steps make 13 widths from 64 to 512 instead of 29, at most
    24 % padding above the degree (from 64; 21 % from 256)."""
    width = 16.0
    while 16 * -(-int(width) // 16) < degree:
        width *= 2**0.25
    return 16 * -(-int(width) // 16)


def add_edges(idx, cost, x, y, rows, cols):
    """The graph idx, cost [N, K] (each row's edges first, then padding: inf cost) with the
    edges (rows, cols) [E] appended to their rows; edges already present are skipped. K grows
    (to a `padded_width`) only where a row runs out of padding. x, y: [N, 3].
    -> (idx [N, K'] int32, cost [N, K'] float32)."""
    n, k = idx.shape
    r, c = unique_edges(rows, cols, n)
    fin = np.isfinite(cost)
    held = np.sort(np.nonzero(fin)[0] * n + idx[fin].astype(np.int64))
    key = r * n + c
    # sorted keys, not a gather of each new edge's row: [E, K] took seconds on 10^5 edges
    present = held[np.minimum(np.searchsorted(held, key), len(held) - 1)] == key
    r, c = r[~present], c[~present]
    slot = np.isfinite(cost).sum(axis=1)[r] + rank_within(r, n)
    width = max(k, padded_width(int(slot.max(initial=-1)) + 1))
    if width > k:
        idx = np.pad(idx, ((0, 0), (0, width - k)))
        cost = np.pad(cost, ((0, 0), (0, width - k)), constant_values=np.inf)
    else:
        idx, cost = idx.copy(), cost.copy()
    idx[r, slot] = c
    cost[r, slot] = np.linalg.norm(x[r] - y[c], axis=1)
    return idx, cost


class Tiers(NamedTuple):
    """The candidate graph on the device, in two tables so that a round's work follows the
    typical degree rather than the hubs' (a few rows hold 2-4x the median's edges): every
    row's first K1 edges in `light`, and the heavy rows (more than K1 edges) whole in
    `heavy`, padded to H rows.

    light_idx, light_cost: [N, K1] int32 / float32 (inf on padding); heavy_idx, heavy_cost:
    [H, K]; heavy_rows: [H] int32, the row of each heavy entry (N on padding); heavy: [N]
    bool, whether a row's edges are in `heavy`; entry: [N] int32, the heavy entry of each
    row (0 for a light row)."""

    light_idx: jax.Array
    light_cost: jax.Array
    heavy_idx: jax.Array
    heavy_cost: jax.Array
    heavy_rows: jax.Array
    heavy: jax.Array
    entry: jax.Array


def tiers(idx: np.ndarray, cost: np.ndarray, split: int) -> Tiers:
    """The padded graph idx, cost [N, K] (each row's edges first) as `Tiers`, K1 = min(split,
    K). Each (H, K) of the heavy table compiles the auction anew (about 3 s with `slack`), so H
    is a power of two, at least N / 8 (about 600-2,000 of 16,384 rows are heavy on table
    pairs), and the heavy width steps by about half octaves from K1 (128, 192,
    288, 416, 608, ...): most pairs of a table then share one or two shapes."""
    n, k = idx.shape
    k1 = min(split, k)
    rows = np.flatnonzero(np.isfinite(cost[:, k1:]).any(axis=1))
    h = max(16, 1 << int(len(rows) - 1).bit_length(), (1 << int(n - 1).bit_length()) // 8)
    kh = k1
    while kh < k:
        kh = 32 * -(-int(kh * 2**0.5) // 32)
    heavy_idx, heavy_cost = np.zeros((h, kh), np.int32), np.full((h, kh), np.inf, np.float32)
    heavy_idx[: len(rows), :k], heavy_cost[: len(rows), :k] = idx[rows], cost[rows]
    heavy_rows = np.full(h, n, np.int32)
    heavy_rows[: len(rows)] = rows
    heavy = np.zeros(n, bool)
    heavy[rows] = True
    entry = np.zeros(n, np.int32)
    entry[rows] = np.arange(len(rows))
    light = (np.ascontiguousarray(idx[:, :k1]), np.ascontiguousarray(cost[:, :k1]))
    tables = (*light, heavy_idx, heavy_cost, heavy_rows, heavy, entry)
    return Tiers(*(jnp.asarray(a) for a in tables))


def matched_candidates(
    x: np.ndarray, y: np.ndarray, m: int, k_near: int, k_sub: int, k_match: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate edges of one pair from an exact matching of subsamples (host, scipy).

    m random points of each cloud are matched exactly (LSA); each x_i's candidates are its
    k_near nearest y and the k_match nearest y to each partner of its k_sub nearest
    subsampled x, and each y_j's the k_match nearest x to each partner of its k_sub nearest
    subsampled y. A far pair's mass goes where the subsamples' matching sends it, and a
    point between two subsampled ones may follow either (a barycentric destination of an
    entropic plan falls between the two, on no surface).

    Args:
      x, y: [N, 3] float64 clouds.
    Returns:
      (rows, cols) [E] int64, edges x_rows -> y_cols, unique.
    """
    n = x.shape[0]
    m, k_sub, k_match = min(m, n), min(k_sub, m), min(k_match, n)
    rng = np.random.default_rng(seed)
    sx, sy = rng.permutation(n)[:m], rng.permutation(n)[:m]
    _, partner = linear_sum_assignment(cdist(x[sx], y[sy]))  # sx[a] -> sy[partner[a]]
    source = np.empty(m, np.int64)
    source[partner] = np.arange(m)
    tree_x, tree_y = cKDTree(x), cKDTree(y)

    def reached(points, sub, to, tree_to):
        """[n, k_sub * k_match]: nearest `tree_to` points to the partners of each point's
        k_sub nearest subsampled points."""
        near = cKDTree(points[sub]).query(points, k_sub, workers=-1)[1].reshape(n, -1)
        return tree_to.query(to[near].reshape(-1, 3), k_match, workers=-1)[1].reshape(n, -1)

    own = np.arange(n)
    x_side = np.column_stack(
        [
            tree_y.query(x, min(k_near, n), workers=-1)[1].reshape(n, -1),
            reached(x, sx, y[sy[partner]], tree_y),
        ]
    )
    y_side = reached(y, sy, x[sx[source]], tree_x)
    rows = np.concatenate([np.repeat(own, x_side.shape[1]), y_side.ravel()])
    cols = np.concatenate([x_side.ravel(), np.repeat(own, y_side.shape[1])])
    return unique_edges(rows, cols, n)


def guide_candidates(x, y, guide, opts: GuideOptions) -> tuple[np.ndarray, np.ndarray]:
    """Candidate edges of one pair from the coarse Sinkhorn's destinations (`coarse_guide`'s
    output; `sparse.candidate_sets`, the row view) -> (rows, cols) [E] int64, unique."""
    ridx, rcost, _, _ = candidate_sets(
        x, y, np.asarray(guide[2]), np.asarray(guide[3]), opts.k_near, opts.k_moved, opts.k_cap
    )
    fin = np.isfinite(rcost)
    return np.nonzero(fin)[0].astype(np.int64), ridx[fin].astype(np.int64)


def rank_matchings(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Permutations [N] matching the k-th point of x to the k-th of y in the order of each
    principal axis of both clouds (3 of them)."""
    both = np.concatenate([x, y])
    axes = np.linalg.svd(both - both.mean(0), full_matrices=False)[2]
    out = []
    for a in axes:
        perm = np.empty(len(x), np.int64)
        perm[np.argsort(x @ a)] = np.argsort(y @ a)
        out.append(perm)
    return out


def padded_graph(x, y, rows, cols, n):
    """Unique edges (rows, cols) as a padded row view on the host (idx [N, K] int32, cost
    [N, K] float32, inf on padding), K the `padded_width` of the largest degree, so that few
    widths compile."""
    r, c = unique_edges(rows, cols, n)
    cost = np.linalg.norm(x[r] - y[c], axis=1)
    width = padded_width(int(np.bincount(r, minlength=n).max()))
    return padded_view(r, c, cost, n, width)
