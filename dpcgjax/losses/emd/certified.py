"""Certified EMD above the exact size: an auction on candidate edges with column generation.

For one pair, with prices p (the dual v = -p of the columns):

1. A coarse Sinkhorn on subsamples (`sparse.coarse_guide`) gives starting prices and predicts
   where each point goes; the candidate edges are each point's nearest points and those
   nearest its predicted destination (`sparse.candidate_sets`).
2. A Jacobi auction with epsilon scaling on the candidate edges: every unassigned row bids
   for its best column at once, each column takes its highest bid. At the end of a phase at
   epsilon every row is within epsilon of its best candidate (epsilon-complementary slackness).
3. Column generation: one tiled pass over all N^2 pairs gives, per row, f_i = min_j (C_ij + p_j)
   and its argmin. (f, -p) is a feasible dual, so mean f - mean p <= EMD (certified, whatever
   the candidates). A row whose best column over all pairs is not among its candidates gets it
   as a new edge, and the last phase runs again.
4. The assignment, completed exactly on the host if a row is left unassigned, is a
   permutation: its mean cost (float64) is a certified upper bound.

The loop stops when the bracket (upper - lower) / upper is at most `gap` or after `rounds`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from dpcgjax.losses.emd.kernels import blockwise
from dpcgjax.losses.emd.options import EMDOptions
from dpcgjax.losses.emd.sparse import _padded_view, candidate_sets, coarse_guide


class Bracket(NamedTuple):
    """A certified bracket of one pair: lower <= EMD <= upper, and the permutation whose mean
    cost is upper (perm[i] is the y matched to x_i), with the rounds of column generation."""

    lower: float
    upper: float
    perm: np.ndarray
    rounds: int


@jax.jit
def best_columns(x, y, price, tiles=(256, 8192)):
    """Over all columns: f_i = min_j (C_ij + price_j) and its argmin, x [N, 3], y [N, 3],
    price [N] -> (f [N], arg [N] int32). One tiled pass; (f, -price) is a feasible dual."""
    n = y.shape[0]

    def step(carry, cost, a_blk, b_blk, r, c, valid):
        best, arg = carry
        p, j = c
        z = jnp.where(valid[None, :], cost + p[None, :], jnp.inf)
        k = jnp.argmin(z, axis=1)
        m = jnp.take_along_axis(z, k[:, None], axis=1)[:, 0]
        better = m < best
        return jnp.where(better, m, best), jnp.where(better, j[k], arg)

    init = lambda t: (jnp.full((t,), jnp.inf, x.dtype), jnp.zeros((t,), jnp.int32))
    return blockwise(x, y, (), (price, jnp.arange(n, dtype=jnp.int32)), step, init, tiles)


@functools.partial(jax.jit, static_argnames=("max_iter",))
def auction(idx, cost, price, eps, span, max_iter: int):
    """One Jacobi auction phase at eps on a padded sparse graph (minimising cost).

    Args:
      idx: [N, K] int32 candidate columns of each row; cost: [N, K] their costs (inf on
        padding); price: [N] starting column prices; eps: bid increment; span: the increment
        of a row with a single candidate (any length above the cost range).
      max_iter: most bidding rounds (a graph without a perfect matching never finishes).
    Returns:
      (person [N] int32: the column of each row, -1 if unassigned; price [N]; rounds).
    """
    n = price.shape[0]
    rows = jnp.arange(n, dtype=jnp.int32)

    def cond(s):
        return (s[0] < max_iter) & jnp.any(s[1] < 0)

    def body(s):
        it, person, owner, price = s
        val = -(cost + price[idx])
        k1 = jnp.argmax(val, axis=1)
        w1 = jnp.take_along_axis(val, k1[:, None], axis=1)[:, 0]
        w2 = jnp.max(jnp.where(jnp.arange(idx.shape[1])[None, :] == k1[:, None], -jnp.inf, val), 1)
        w2 = jnp.where(jnp.isfinite(w2), w2, w1 - span)
        col = idx[rows, k1]
        bid = price[col] + (w1 - w2) + eps
        target = jnp.where(person < 0, col, n)  # n: a slot for rows that do not bid
        top = jnp.full(n + 1, -jnp.inf, price.dtype).at[target].max(bid)
        wins = (person < 0) & (bid >= top[target])
        winner = jnp.full(n + 1, n, jnp.int32).at[jnp.where(wins, target, n)].min(rows)[:n]
        got = winner < n
        loser = jnp.where(got, owner, -1)
        person = person.at[jnp.where(loser >= 0, loser, n)].set(-1, mode="drop")
        person = person.at[jnp.where(got, winner, n)].set(rows, mode="drop")
        owner = jnp.where(got, winner, owner)
        price = jnp.where(got, top[:n], price)
        return it + 1, person, owner, price

    init = (jnp.int32(0), jnp.full(n, -1, jnp.int32), jnp.full(n, -1, jnp.int32), price)
    it, person, _, price = lax.while_loop(cond, body, init)
    return person, price, it


def complete_permutation(x: np.ndarray, y: np.ndarray, person: np.ndarray) -> np.ndarray:
    """The auction's partial assignment person [N] (-1: unassigned) completed to a
    permutation: the unassigned rows and free columns are matched exactly (scipy LSA)."""
    perm = person.copy()
    free_rows = np.flatnonzero(perm < 0)
    if free_rows.size:
        taken = np.zeros(len(perm), bool)
        taken[perm[perm >= 0]] = True
        free_cols = np.flatnonzero(~taken)
        _, c = linear_sum_assignment(cdist(x[free_rows], y[free_cols]))
        perm[free_rows] = free_cols[c]
    return perm


def _eps_levels(start: float, end: float, factor: float) -> list[float]:
    levels = [start]
    while levels[-1] * factor > end:
        levels.append(levels[-1] * factor)
    return levels + [end] if levels[-1] > end else levels


def certified_pair(x: np.ndarray, y: np.ndarray, opts: EMDOptions) -> Bracket:
    """The certified bracket of one pair of centred clouds x, y: [N, 3] (see the module)."""
    n = x.shape[0]
    x64, y64 = np.asarray(x, np.float64), np.asarray(y, np.float64)
    xj, yj = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    sub = jnp.asarray(np.random.default_rng(0).permutation(n)[: min(opts.coarse, n)], jnp.int32)
    guide = coarse_guide(xj, yj, sub, opts)
    ridx, rcost, _, _ = candidate_sets(
        x, y, np.asarray(guide[2]), np.asarray(guide[3]), opts.k_near, opts.k_moved, opts.k_cap
    )
    fin = np.isfinite(rcost)
    rows = np.broadcast_to(np.arange(n)[:, None], ridx.shape)[fin].astype(np.int64)
    cols = ridx[fin].astype(np.int64)
    span = float(np.linalg.norm(np.ptp(np.concatenate([x64, y64]), axis=0))) + 1.0
    price = -jnp.asarray(guide[1], jnp.float32)  # the coarse column potential as a start
    levels = _eps_levels(opts.auction_eps_start * span, opts.auction_eps_end * span, 0.25)
    lower, upper, perm, best_perm = -np.inf, np.inf, None, None
    for rnd in range(opts.rounds):
        idx, cost = _graph(x64, y64, rows, cols, n)
        for eps in levels if rnd == 0 else levels[-1:]:
            person, price, _ = auction(
                idx, cost, price, jnp.float32(eps), jnp.float32(span), opts.auction_iters
            )
        perm = complete_permutation(x64, y64, np.asarray(person))
        up = float(np.linalg.norm(x64 - y64[perm], axis=1).mean())
        if up < upper:
            upper, best_perm = up, perm
        f, arg = best_columns(xj, yj, price)
        f, arg = np.asarray(f, np.float64), np.asarray(arg)
        lower = max(lower, float(f.mean() - np.asarray(price, np.float64).mean()))
        if upper - lower <= opts.gap * upper:
            break
        # Rows whose best column over all pairs is no candidate: add it (column generation).
        pr = np.asarray(price, np.float64)
        own = np.min(np.asarray(cost, np.float64) + pr[np.asarray(idx)], axis=1)
        new = f < own - levels[-1]
        if not new.any():
            break
        rows = np.concatenate([rows, np.flatnonzero(new)])
        cols = np.concatenate([cols, arg[new]])
    return Bracket(min(lower, upper), upper, best_perm, rnd + 1)


def _graph(x, y, rows, cols, n):
    """Unique edges (rows, cols) as a padded row view (idx [N, K] int32, cost [N, K] float32,
    inf on padding), K rounded up to a multiple of 16 so that few widths compile."""
    key = np.unique(rows * n + cols)
    r, c = key // n, key % n
    cost = np.linalg.norm(x[r] - y[c], axis=1)
    width = 16 * -(-int(np.bincount(r, minlength=n).max()) // 16)
    idx, val = _padded_view(r, c, cost, n, width)
    return jnp.asarray(idx), jnp.asarray(val)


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
    lower = jnp.asarray(np.nextafter(np.float32(lower), np.float32(-np.inf)))
    upper = jnp.asarray(np.nextafter(np.float32(upper), np.float32(np.inf)))
    return upper, lower, upper
