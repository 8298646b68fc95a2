"""Certified EMD above the exact size: an auction on candidate edges with column generation.

For one pair, with prices p (the dual v = -p of the columns):

1. The candidate edges are each point's nearest points and those nearest the partners, in an
   exact matching of subsamples, of its nearest subsampled points (`matched_candidates`; or,
   with candidates="guide", those nearest the coarse Sinkhorn's predicted destination,
   `sparse.candidate_sets`). A coarse Sinkhorn on subsamples (`sparse.coarse_guide`) gives
   the starting prices.
2. A Jacobi auction with epsilon scaling on the candidate edges: every unassigned row bids
   for its best column at once, each column takes its highest bid. At the end of a phase at
   epsilon every row is within epsilon of its best candidate (epsilon-complementary slackness).
3. Column generation: one tiled pass over all N^2 pairs gives, per row, f_i = min_j (C_ij + p_j)
   and its argmin. (f, -p) is a feasible dual, so mean f - mean p <= EMD (certified, whatever
   the candidates); near the target a second pass gives g_j = min_i (C_ij - f_i) >= -p_j, and
   the bound mean f + mean g of the feasible (f, g). A row whose best column over all pairs is
   not among its candidates gets it and the columns nearest it as new edges, and the last
   phase runs again.
4. The assignment is completed on the host into a permutation, whose mean cost (float64) is
   a certified upper bound: by successive shortest paths on the candidate graph (the
   Hungarian method's augmentations from the auction's state, `path_repair`, the default),
   which leaves prices tight with it for the next full pass; or, with that off, exactly on a
   neighbourhood of the rows left unassigned and the rows on the cheapest alternating paths
   from them to the free columns.

The loop stops when the bracket (upper - lower) / upper is at most `gap` or after `rounds`.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from dpcgjax.losses.checks import blocks
from dpcgjax.losses.emd.bounds import Bracket
from dpcgjax.losses.emd.kernels import blockwise
from dpcgjax.losses.emd.merged import merge, merged_bracket, worth_merging
from dpcgjax.losses.emd.options import EMDOptions
from dpcgjax.losses.emd.sparse import (
    _padded_view,
    _rank_within,
    candidate_sets,
    coarse_guide,
    unique_edges,
)


@functools.partial(jax.jit, static_argnames=("tiles", "group"))
def best_columns(x, y, price, tiles=(128, 16384), group=512):
    """Over all columns: f_i = min_j (C_ij + price_j) and its argmin, x [N, 3], y [M, 3],
    price [M] -> (f [N], arg [N] int32). One tiled pass; (f, -price) is a feasible dual.

    The pass takes minimums only, per `group` consecutive columns (XLA's CPU argmin over a
    wide block costs as much again as the distances); the argmin is then searched within
    each row's best group alone.
    """
    m = y.shape[0]
    group = min(group, m)
    tiles = (tiles[0], group * max(1, min(tiles[1], m) // group))  # tiles of whole groups

    def step(carry, cost, a_blk, b_blk, r, c, valid):
        best, start = carry
        p, j = c
        z = jnp.where(valid[None, :], cost + p[None, :], jnp.inf)
        per_group = z.reshape(z.shape[0], -1, group).min(axis=2)
        k = jnp.argmin(per_group, axis=1)
        low = jnp.take_along_axis(per_group, k[:, None], axis=1)[:, 0]
        better = low < best
        return jnp.where(better, low, best), jnp.where(better, j[0] + k * group, start)

    init = lambda t: (jnp.full((t,), jnp.inf, x.dtype), jnp.zeros((t,), jnp.int32))
    cols = (price, jnp.arange(m, dtype=jnp.int32))
    f, start = blockwise(x, y, (), cols, step, init, tiles)
    # the argmin within each row's group (columns start .. start + group - 1, padding at inf)
    y_pad = jnp.concatenate([y, jnp.zeros((group, 3), y.dtype)])
    p_pad = jnp.concatenate([price, jnp.full((group,), jnp.inf, price.dtype)])

    def within(args):
        a, s = args
        j = s[:, None] + jnp.arange(group)[None, :]
        d = jnp.sqrt(jnp.sum((a[:, None, :] - y_pad[j]) ** 2, axis=-1))
        return s + jnp.argmin(d + p_pad[j], axis=1).astype(jnp.int32)

    rows = 256
    arg = lax.map(within, (blocks(x, rows, 0.0), blocks(start, rows, 0)))
    return f, arg.reshape(-1)[: x.shape[0]]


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
    slot = np.isfinite(cost).sum(axis=1)[r] + _rank_within(r, n)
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


def _column_owners(person):
    """The row holding each column of a partial assignment person [N] (-1: none) -> [N]
    int32 (`_owners` on the device)."""
    n = person.shape[0]
    rows = jnp.arange(n, dtype=jnp.int32)
    return jnp.full(n + 1, -1, jnp.int32).at[jnp.where(person >= 0, person, n)].set(rows)[:n]


def _bids(idx, cost, price, slot, span):
    """The bids of the rows whose edges are rows `slot` [W] of the table idx, cost [R, K]:
    each one's best column [W] and its bid price + (w1 - w2) [W] (without eps), for the best
    and second best values w = -(C + p) (a row with one candidate: w2 = w1 - span)."""
    cand = idx[slot]
    val = -(cost[slot] + price[cand])
    k1 = jnp.argmax(val, axis=1)
    w1 = jnp.take_along_axis(val, k1[:, None], axis=1)[:, 0]
    w2 = jnp.max(jnp.where(jnp.arange(idx.shape[1])[None, :] == k1[:, None], -jnp.inf, val), 1)
    w2 = jnp.where(jnp.isfinite(w2), w2, w1 - span)
    col = jnp.take_along_axis(cand, k1[:, None], axis=1)[:, 0]
    return col, price[col] + (w1 - w2)


@functools.partial(jax.jit, static_argnames=("max_iter", "width"))
def auction(graph: Tiers, price, person, eps, span, tail, max_iter: int, width: int):
    """One auction phase at eps on the candidate graph (minimising cost), from a partial
    assignment whose assigned rows are eps-complementary-slack (all -1: a fresh phase).

    Each round, up to `width` unassigned light rows and width / 8 heavy ones bid at once for
    their best column and each column takes its highest bid. Bidding on compacted sets keeps a
    round's work at width x K1 + width / 8 x K: the last rounds of a phase have only a few
    unassigned rows.

    Args:
      graph: the candidate graph (`tiers`); price: [N] column prices; person: [N] int32 the
        column of each row, -1 if unassigned; eps: bid increment; span: the increment of a
        row with a single candidate (any length above the cost range); tail: the phase ends
        once at most this many rows are unassigned (the caller matches the rest exactly).
      max_iter: most bidding rounds (a graph without a perfect matching never finishes).
      width: most light rows bidding in one round.
    Returns:
      (person [N] int32, -1 where still unassigned; price [N]; rounds).
    """
    n = person.shape[0]
    h = graph.heavy_rows.shape[0]
    rows = jnp.arange(n, dtype=jnp.int32)
    owner = _column_owners(person)
    heavy_rows = jnp.concatenate([graph.heavy_rows, jnp.array([n], jnp.int32)])

    def cond(s):
        return (s[0] < max_iter) & (jnp.sum(s[1] < 0) > tail)

    w_light, w_heavy = min(width, n), max(1, min(h, width // 8))

    def body(s):
        it, person, owner, price = s
        free = person < 0
        light = jnp.nonzero(free & ~graph.heavy, size=w_light, fill_value=n)[0]
        free_heavy = free[jnp.minimum(graph.heavy_rows, n - 1)] & (graph.heavy_rows < n)
        entry = jnp.nonzero(free_heavy, size=w_heavy, fill_value=h)[0]
        col_l, bid_l = _bids(
            graph.light_idx, graph.light_cost, price, jnp.where(light < n, light, 0), span
        )
        slot = jnp.where(entry < h, entry, 0)
        col_h, bid_h = _bids(graph.heavy_idx, graph.heavy_cost, price, slot, span)
        ids = jnp.concatenate([light, heavy_rows[entry]]).astype(jnp.int32)
        valid = ids < n
        bid = jnp.concatenate([bid_l, bid_h]) + eps
        target = jnp.where(valid, jnp.concatenate([col_l, col_h]), n)  # n: padding's slot
        top = jnp.full(n + 1, -jnp.inf, price.dtype).at[target].max(bid)
        wins = valid & (bid >= top[target])
        winner = jnp.full(n + 1, n, jnp.int32).at[jnp.where(wins, target, n)].min(ids)[:n]
        got = winner < n
        loser = jnp.where(got, owner, -1)
        person = person.at[jnp.where(loser >= 0, loser, n)].set(-1, mode="drop")
        person = person.at[jnp.where(got, winner, n)].set(rows, mode="drop")
        owner = jnp.where(got, winner, owner)
        price = jnp.where(got, top[:n], price)
        return it + 1, person, owner, price

    it, person, _, price = lax.while_loop(cond, body, (jnp.int32(0), person, owner, price))
    return person, price, it


@functools.partial(jax.jit, static_argnames=("max_iter", "capacity"))
def auction_queue(graph: Tiers, price, person, eps, span, max_iter: int, capacity: int):
    """The last phase of an auction at eps: the few unassigned rows (at most `capacity` of
    them; any beyond stay unassigned) bid from a queue until none is left.

    In this phase a bid either takes a free column or displaces one row, which takes the
    bidder's place in the queue, so the queue never grows and a round touches only its
    `capacity` rows: no pass over all N rows as in `auction`, whose rounds here cost ~30x
    more while moving one displacement chain a step each.

    Args and returns as `auction` (without tail and width); max_iter: most rounds.
    """
    n = person.shape[0]
    owner = _column_owners(person)
    queue = jnp.nonzero(person < 0, size=capacity, fill_value=n)[0].astype(jnp.int32)
    order = jnp.arange(capacity)

    def cond(s):
        return (s[0] < max_iter) & jnp.any(s[1] < n)

    def body(s):
        it, queue, person, owner, price = s
        valid = queue < n
        row = jnp.where(valid, queue, 0)
        col_l, bid_l = _bids(graph.light_idx, graph.light_cost, price, row, span)
        col_h, bid_h = _bids(graph.heavy_idx, graph.heavy_cost, price, graph.entry[row], span)
        heavy = graph.heavy[row]
        col = jnp.where(heavy, col_h, col_l)
        bid = jnp.where(heavy, bid_h, bid_l) + eps
        # the highest bid on each column wins (ties: the first in the queue)
        same = (col[:, None] == col[None, :]) & valid[None, :]
        higher = (bid[None, :] > bid[:, None]) | (
            (bid[None, :] == bid[:, None]) & (order[None, :] < order[:, None])
        )
        wins = valid & ~jnp.any(same & higher, axis=1)
        target = jnp.where(wins, col, n)
        prev = jnp.where(wins, owner[jnp.minimum(col, n - 1)], -1)
        person = person.at[jnp.where(prev >= 0, prev, n)].set(-1, mode="drop")
        person = person.at[jnp.where(wins, queue, n)].set(col, mode="drop")
        owner = owner.at[target].set(queue, mode="drop")
        price = price.at[target].set(bid, mode="drop")
        queue = jnp.where(wins, jnp.where(prev >= 0, prev, n), queue)
        return it + 1, queue, person, owner, price

    state = (jnp.int32(0), queue, person, owner, price)
    it, _, person, _, price = lax.while_loop(cond, body, state)
    return person, price, it


@jax.jit
def slack(graph: Tiers, price, person):
    """Per row [N] each: the slack (C_i,person(i) + p_person(i)) - min_k (C_ik + p_k) >= 0
    of its column over its best candidate, that best value min_k (C_ik + p_k), and its
    column's cost C_i,person(i) (inf where unassigned)."""
    n = person.shape[0]

    def table(idx, cost, mine_col):
        z = cost + price[idx]
        best = jnp.min(z, axis=1)
        mine = idx == mine_col[:, None]
        own = jnp.min(jnp.where(mine, cost, jnp.inf), axis=1)
        reduced = jnp.min(jnp.where(mine, z, jnp.inf), axis=1)
        return reduced - best, best, own

    light = table(graph.light_idx, graph.light_cost, person)
    heavy = table(graph.heavy_idx, graph.heavy_cost, person[jnp.minimum(graph.heavy_rows, n - 1)])
    # a heavy row's own values replace its light ones (padding entries, row N, are dropped)
    return tuple(a.at[graph.heavy_rows].set(b, mode="drop") for a, b in zip(light, heavy))


def _owners(person: np.ndarray) -> np.ndarray:
    """The row holding each column of a partial assignment person [N] (-1: none) -> [N]."""
    owner = np.full(len(person), -1)
    owner[person[person >= 0]] = np.flatnonzero(person >= 0)
    return owner


def complete_permutation(
    x: np.ndarray,
    y: np.ndarray,
    person: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray] | None = None,
    hops: int = 2,
    fan: int = 6,
    limit: int = 3000,
    chains: np.ndarray | None = None,
) -> np.ndarray:
    """The auction's partial assignment person [N] (-1: unassigned) completed to a
    permutation, exactly on a neighbourhood of the unassigned rows (scipy LSA).

    With the candidate graph (idx [N, K], cost [N, K]), the rows re-solved are the unassigned
    ones, the rows `chains` [R] (e.g. `chain_rows`) and, `hops` times over, the owners of
    their `fan` cheapest candidate columns (while at most `limit` rows); they are matched
    exactly to the columns they held and the free ones. Without the graph only the
    unassigned rows (and `chains`) are.
    """
    perm = person.copy()
    rows = np.flatnonzero(perm < 0)
    if not rows.size:
        return perm
    if chains is not None:
        rows = np.union1d(rows, chains)
    owner = _owners(perm)
    for _ in range(hops if graph is not None else 0):
        idx, cost = graph
        near = np.take_along_axis(idx[rows], np.argsort(cost[rows], axis=1)[:, :fan], axis=1)
        grown = np.union1d(rows, owner[near.ravel()][owner[near.ravel()] >= 0])
        if len(grown) > limit:
            break
        rows = grown
    cols = np.concatenate([perm[rows][perm[rows] >= 0], np.flatnonzero(owner < 0)])
    _, c = linear_sum_assignment(cdist(x[rows], y[cols]))
    perm[rows] = cols[c]
    return perm


def chain_rows(idx, cost, price, person, limit: int = 3000) -> np.ndarray:
    """Rows on the cheapest alternating paths from the unassigned rows to the free columns.

    The residual graph has an arc from row i to each candidate column k, weighted by its
    reduced cost C_ik + p_k - min_k' (C_ik' + p_k') >= 0, and an arc from each held column
    to its row (weight 0); one Dijkstra from all unassigned rows at once reaches the free
    columns. A free column far from every unassigned row is reached through a chain of
    displacements, which a neighbourhood of the unassigned rows misses.

    Args:
      idx, cost: [N, K] the candidate graph (inf cost on padding); price: [N];
      person: [N] int the column of each row, -1 if unassigned.
      limit: most rows returned (the paths of the nearest free columns first).
    Returns:
      rows [R] int64, sorted, the unassigned rows among them.
    """
    n = len(person)
    start = np.flatnonzero(person < 0)
    owner = _owners(person)
    fin = np.isfinite(cost)
    z = np.where(fin, cost + price[idx], np.inf)
    red = (z - z.min(axis=1, keepdims=True))[fin]
    held = np.flatnonzero(owner >= 0)
    src = np.concatenate([np.nonzero(fin)[0], n + held])
    dst = np.concatenate([n + idx[fin], owner[held]])
    # A small floor keeps zero-weight arcs as arcs in the sparse matrix.
    weight = np.concatenate([red, np.zeros(len(held))]) + 1e-12
    graph = csr_matrix((weight, (src, dst)), shape=(2 * n, 2 * n))
    dist, pred, _ = dijkstra(graph, indices=start, min_only=True, return_predecessors=True)
    free = n + np.flatnonzero(owner < 0)
    free = free[np.isfinite(dist[free])]
    keep = set(start.tolist())
    for node in free[np.argsort(dist[free], kind="stable")]:
        while node >= 0 and not (node < n and node in keep):
            if node < n:
                keep.add(int(node))
            node = pred[node]
        if len(keep) >= limit:
            break
    return np.asarray(sorted(keep), np.int64)


def _trace_path(pred: np.ndarray, end: int) -> list[int]:
    """The nodes of Dijkstra's tree path that ends at `end`, from its source."""
    path = [end]
    while pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def _edge_list(idx: np.ndarray, cost: np.ndarray):
    """The padded graph idx, cost [N, K] as flat edges in row order -> (indptr [N + 1],
    rows [E], cols [E] int64, costs [E] float64)."""
    fin = np.isfinite(cost)
    indptr = np.concatenate([[0], np.cumsum(fin.sum(axis=1))])
    rows = np.repeat(np.arange(len(idx)), np.diff(indptr))
    return indptr, rows, idx[fin].astype(np.int64), cost[fin].astype(np.float64)


def _residual_graph(indptr, cols, reduced, owner) -> csr_matrix:
    """The assignment's residual graph on 2N nodes (rows, then N + columns): row i -> each
    of its columns, weighted by the edge's reduced cost (values down to -eps, the auction's
    slack, read as 0), and column j -> its owner row (weight 0). A row's arc to its own column
    only closes a zero cycle, so it stays. Rows come in order, so the CSR arrays are written
    directly; a small floor keeps zero weights as arcs."""
    n = len(owner)
    held = owner >= 0
    ptr = np.concatenate([indptr, indptr[-1] + np.cumsum(held)])
    indices = np.concatenate([n + cols, owner[held]])
    data = np.concatenate([np.maximum(reduced, 0.0), np.zeros(int(held.sum()))]) + 1e-12
    return csr_matrix((data, indices, ptr), shape=(2 * n, 2 * n))


def shortest_path_completion(
    idx: np.ndarray, cost: np.ndarray, price: np.ndarray, person: np.ndarray, tol: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Completes a partial assignment on the candidate graph by successive shortest paths.

    The Hungarian method's augmentations: one Dijkstra on reduced costs from all unassigned
    rows at once, then augmentation along vertex-disjoint shortest paths to free columns,
    then the column prices lowered by the distances (capped at the longest path taken), so
    that every reduced cost stays >= 0 and the new matched edges are tight. Started from an
    eps-complementary-slack auction state, reduced costs down to -eps are read as 0, so the
    result is optimal on the graph up to that slack; a row further than `tol` from its best
    candidate starts unassigned (the method needs its matched edges tight).

    Args:
      idx, cost: [N, K] the candidate graph (inf cost on padding); it must hold a perfect
        matching (the rank matchings guarantee one).
      price: [N] column prices (rows minimise C_ik + p_k).
      person: [N] int, the column of each row, -1 if unassigned.
      tol: the largest slack C_i,person(i) + p_person(i) - min_k (C_ik + p_k) kept (up to
        float32 rounding of the values).
    Returns:
      (perm [N] int64, a permutation; price [N] float64, the prices it is tight under).
    """
    n = len(person)
    perm, p = np.asarray(person, np.int64).copy(), np.asarray(price, np.float64).copy()
    # Flat edges: each round's work is one pass over the E edges, not several over N x K.
    indptr, rows, cols, c = _edge_list(np.asarray(idx), np.asarray(cost))
    z = c + p[cols]
    own = np.full(n, -1)  # the edge of each row's own column
    hit = np.flatnonzero(cols == perm[rows])
    own[rows[hit]] = hit
    slack = np.where(own >= 0, z[own], np.inf) - np.minimum.reduceat(z, indptr[:-1])
    # The auction bids in float32: a row whose last bid left it exactly eps-slack reads up
    # to a few float32 ulps of its values above eps (about 2,500 rows of 16,384 at eps 1e-4).
    # Freeing them only re-solved rows that were already eps-optimal.
    rounding = 8 * np.finfo(np.float32).eps * float(np.max(np.abs(z)))
    free = slack > tol + rounding  # also a column that is not among the row's edges
    perm[free], own[free] = -1, -1
    limit = None
    while (perm < 0).any():
        z = c + p[cols]
        start = np.flatnonzero(perm < 0)
        u = np.where(perm >= 0, z[own], np.minimum.reduceat(z, indptr[:-1]))
        owner = _owners(perm)
        reduced = z - u[rows]
        graph = _residual_graph(indptr, cols, reduced, owner)
        if limit is None:  # a first search radius: a few typical steps from the free rows
            step = np.maximum(reduced[np.isin(rows, start)], 0.0)
            limit = 4.0 * float(np.mean(step)) + 1e-9
        # Dijkstra stops at `limit`: only the region near the free rows is searched, and the
        # radius grows until a free column is reached.
        while True:
            dist, pred, _ = dijkstra(
                graph, indices=start, min_only=True, return_predecessors=True, limit=limit
            )
            ends = n + np.flatnonzero(owner < 0)
            ends = ends[np.isfinite(dist[ends])]
            if ends.size:
                break
            if np.isinf(limit):
                raise ValueError("the candidate graph holds no perfect matching")
            limit = 4.0 * limit if limit < 1e6 else np.inf
        used = np.zeros(2 * n, bool)
        reach = 0.0
        for end in ends[np.argsort(dist[ends], kind="stable")]:
            path = _trace_path(pred, int(end))
            if used[path].any():
                continue
            used[path] = True
            reach = dist[end]
            for r, col in zip(path[0::2], path[1::2]):
                perm[r] = col - n
                e = indptr[r] + np.flatnonzero(cols[indptr[r] : indptr[r + 1]] == col - n)
                own[r] = e[np.argmin(c[e])]
        p -= np.minimum(dist[n:], reach)
    return perm, p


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


def guide_candidates(x, y, guide, opts: EMDOptions) -> tuple[np.ndarray, np.ndarray]:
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


def certified_pair(
    x: np.ndarray, y: np.ndarray, opts: EMDOptions, trace: list | None = None
) -> Bracket:
    """The certified bracket of one pair of centred clouds x, y: [N, 3] (see the module).

    With a list as `trace`, one dict per round is appended to it (eps, bounds, edges added,
    rows left to the exact repair): the benchmarks read it. Clouds that repeat points are
    solved exactly through their merged points (`merged`) where that problem is small."""
    n = x.shape[0]
    mx, my = merge(x), merge(y)
    if worth_merging(mx, my, n):
        out = merged_bracket(x, y, mx, my)
        if out is not None:
            return out
    x64, y64 = np.asarray(x, np.float64), np.asarray(y, np.float64)
    xj, yj = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    sub = jnp.asarray(np.random.default_rng(0).permutation(n)[: min(opts.coarse, n)], jnp.int32)
    guide = coarse_guide(xj, yj, sub, opts)
    if opts.candidates == "matched":
        rows, cols = matched_candidates(
            x64, y64, opts.coarse, opts.k_near, opts.match_points, opts.k_match
        )
    else:
        rows, cols = guide_candidates(x, y, guide, opts)
    # Rank matchings along the principal axes: with them the graph has a perfect matching
    # whatever the candidates (a blob's kNN graph may have none: mass has to travel far).
    ranks = rank_matchings(x64, y64)
    rows = np.concatenate([rows, np.tile(np.arange(n), len(ranks))])
    cols = np.concatenate([cols, np.concatenate(ranks)])
    span = float(np.linalg.norm(np.ptp(np.concatenate([x64, y64]), axis=0))) + 1.0
    price = -jnp.asarray(guide[1], jnp.float32)  # the coarse column potential as a start
    width, iters = min(n, opts.auction_width), opts.auction_iters
    tail = jnp.int32(int(opts.auction_tail * n))
    queue = max(16, min(64, 1 << int(tail).bit_length()))  # the last phase: at most 64 bid
    eps, floor = opts.auction_eps_start * span, opts.auction_eps_end * span
    person = jnp.full(n, -1, jnp.int32)
    host_idx, host_cost = _graph(x64, y64, rows, cols, n)
    graph = tiers(host_idx, host_cost, opts.auction_split)
    tree_y = cKDTree(y64)
    lower, upper, best_perm = -np.inf, np.inf, None
    for rnd in range(opts.rounds):
        done = rnd + 1
        # Epsilon scaling, each phase warm-started from the rows still eps-slack, down to an
        # eps that costs at most half the gap budget (the assignment is eps-optimal).
        while True:
            person, price, _ = auction(
                graph, price, person, jnp.float32(eps), jnp.float32(span), tail, iters, width
            )
            row_slack, best, own = (np.asarray(a, np.float64) for a in slack(graph, price, person))
            est = own[np.isfinite(own)].mean()
            if not np.isfinite(est):
                est = 0.0
            if eps <= max(floor, 0.5 * opts.gap * est):
                # The last rows of the last phase displace one row at a time: they bid from a
                # queue; the rows still left are repaired exactly.
                person, price, _ = auction_queue(
                    graph,
                    price,
                    person,
                    jnp.float32(eps),
                    jnp.float32(span),
                    opts.auction_final_iters,
                    queue,
                )
                row_slack, best, _ = (
                    np.asarray(a, np.float64) for a in slack(graph, price, person)
                )
                break
            eps = max(0.25 * eps, floor)
            person = jnp.where(jnp.asarray(row_slack <= eps), person, -1)
        person_h = np.asarray(person)
        if opts.path_repair:
            # The graph's eps-optimal completion; its prices are tight with it, so the full
            # pass below bounds from the graph's own optimum.
            perm, tight_price = shortest_path_completion(
                host_idx, host_cost, np.asarray(price, np.float64), person_h, tol=eps
            )
            price, person = jnp.asarray(tight_price, jnp.float32), jnp.asarray(perm, jnp.int32)
            row_slack, best, _ = (np.asarray(a, np.float64) for a in slack(graph, price, person))
        else:
            chains = None
            if opts.chain_repair and (person_h < 0).any():
                chains = chain_rows(host_idx, host_cost, np.asarray(price, np.float64), person_h)
            perm = complete_permutation(x64, y64, person_h, (host_idx, host_cost), chains=chains)
        up = float(np.linalg.norm(x64 - y64[perm], axis=1).mean())
        if up < upper:
            upper, best_perm = up, perm
        f, arg = (np.asarray(a) for a in best_columns(xj, yj, price))
        low = float(f.astype(np.float64).mean() - np.asarray(price, np.float64).mean())
        one_sided, g = low, None
        if (
            opts.tight_columns
            or rnd == opts.rounds - 1
            or upper - low <= opts.second_pass * opts.gap * upper
        ):
            # The columns' side, g_j = min_i (C_ij - f_i) >= -p_j: (f, g) is feasible and
            # its bound is higher. A second full pass, so only once the bound is near.
            g, tight = (np.asarray(a) for a in best_columns(yj, xj, -f))
            low = float(f.astype(np.float64).mean() + g.astype(np.float64).mean())
        if low > lower:
            lower, best_price = low, (np.asarray(price) if g is None else -g)
        f = f.astype(np.float64)
        if trace is not None:
            trace.append(
                dict(
                    eps=eps,
                    lower=low,
                    upper=up,
                    graph=float(best.mean() - np.asarray(price, np.float64).mean()),
                    one_sided=one_sided,
                    left=int(np.sum(np.asarray(person) < 0)),
                    violated=int(np.sum(f < best - eps)),
                    width=host_idx.shape[1],
                )
            )
        if upper - lower <= opts.gap * upper:
            break
        # Rows whose best column over all pairs is no candidate: add it and the columns nearest
        # it (column generation; the reduced cost C_ij + p_j varies slowly from one column to
        # its neighbours, and one edge per row per pass made many passes), and let them bid.
        new = f < best - eps
        if new.any():
            near = tree_y.query(y64[arg[new]], min(n, opts.k_grow + 1))[1]
            near = np.column_stack([arg[new], near.reshape(len(near), -1)])
            add_r, add_c = np.repeat(np.flatnonzero(new), near.shape[1]), near.ravel()
            if opts.tight_columns:
                # Each column's tight row under (f, g): an edge of the improved dual's support.
                add_r, add_c = np.concatenate([add_r, tight]), np.concatenate([add_c, np.arange(n)])
            host_idx, host_cost = add_edges(host_idx, host_cost, x64, y64, add_r, add_c)
            graph = tiers(host_idx, host_cost, opts.auction_split)
            person = jnp.where(jnp.asarray(new), -1, person)
            # Their bids displace rows along long chains: at a small eps each step of such a
            # chain is a round, so the eps rises again (warm) and falls by 4 per phase.
            eps = min(16 * eps, opts.auction_eps_start * span)
        elif eps > floor:
            eps = max(0.25 * eps, floor)
        else:
            break
        if opts.reprice and g is not None:
            # The columns' side of the dual as the new prices: feasible with f and a higher
            # bound; rows no longer eps-slack under them bid again.
            price = jnp.asarray(-g, jnp.float32)
            row_slack = np.asarray(slack(graph, price, person)[0])
        person = jnp.where(jnp.asarray(row_slack <= eps), person, -1)
    return Bracket(min(lower, upper), upper, best_perm, best_price, done)


def _graph(x, y, rows, cols, n):
    """Unique edges (rows, cols) as a padded row view on the host (idx [N, K] int32, cost
    [N, K] float32, inf on padding), K the `padded_width` of the largest degree, so that few
    widths compile."""
    r, c = unique_edges(rows, cols, n)
    cost = np.linalg.norm(x[r] - y[c], axis=1)
    width = padded_width(int(np.bincount(r, minlength=n).max()))
    return _padded_view(r, c, cost, n, width)


def certified_batch(x, y, opts: EMDOptions):
    """`certified_pair` over a batch x, y: [B, N, 3] (concrete) -> (value, lower, upper), each
    [B] float32: the value is the upper bound (the cost of a real matching), rounded up so
    that lower <= value = upper holds in float32 as well."""
    from tqdm.auto import tqdm

    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    show = opts.progress if opts.progress is not None else x.shape[1] >= 8192
    lower, upper = [], []
    for b in tqdm(range(x.shape[0]), desc="emd", disable=not show, leave=False):
        c = np.concatenate([x[b], y[b]]).astype(np.float64).mean(axis=0)
        out = certified_pair(x[b] - c, y[b] - c, opts)
        lower.append(out.lower)
        upper.append(out.upper)
    warn_if_wide(np.asarray(lower), np.asarray(upper), opts.gap, opts.rounds)
    lower = jnp.asarray(np.nextafter(np.float32(lower), np.float32(-np.inf)))
    upper = jnp.asarray(np.nextafter(np.float32(upper), np.float32(np.inf)))
    return upper, lower, upper


def warn_if_wide(lower: np.ndarray, upper: np.ndarray, gap: float, rounds: int) -> None:
    """A one-line RuntimeWarning when a pair's bracket (upper - lower) / upper [B] is wider
    than `gap`: its value, a real matching's cost, may then lie that far above the EMD."""
    wide = (upper - lower) > gap * upper * (1 + 1e-9)
    if wide.any():
        rel = (upper - lower) / np.maximum(upper, 1e-30)
        worst = int(np.argmax(rel))
        warnings.warn(
            f"emd: the certified bracket of {int(wide.sum())} of {len(wide)} pairs is wider "
            f"than gap={gap:g} after {rounds} rounds (worst: pair {worst}, "
            f"[{lower[worst]:.6g}, {upper[worst]:.6g}], {100 * rel[worst]:.2f} %); its value "
            "may be that much above the EMD: raise rounds= or read return_bounds=True",
            RuntimeWarning,
            stacklevel=4,
        )
