"""The certified solver's device kernels: the full pass over all pairs (`best_columns`), the
Jacobi auction on the candidate graph (`auction`, `auction_queue`) and its slack readout."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from dpcgjax.losses.checks import blocks
from dpcgjax.losses.emd.candidates import Tiers
from dpcgjax.losses.emd.kernels import blockwise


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


def _column_owners(person):
    """The row holding each column of a partial assignment person [N] (-1: none) -> [N]
    int32 (`repair.owners` on the host)."""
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
