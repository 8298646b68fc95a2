"""Certified EMD above the exact size: an auction on candidate edges with column generation.

For one pair, with prices p (the dual v = -p of the columns):

1. The candidate edges are each point's nearest points and those nearest the partners, in an
   exact matching of subsamples, of its nearest subsampled points (`matched_candidates`; or,
   with candidates="guide", those nearest the coarse Sinkhorn's predicted destination,
   `sparse.candidate_sets`); module `candidates` holds them and the padded graph. A coarse
   Sinkhorn on subsamples (`sparse.coarse_guide`) gives the starting prices.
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

The loop stops when the bracket (upper - lower) / upper is at most `gap` or after `rounds`
(a bracket still wider is a RuntimeWarning). The auction kernels live in `auction`, the host
repair in `repair`; this module is the driver, a loop over an explicit `Search` state. Clouds
that repeat points go to `merged` instead (exact, where their merged problem is small).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from dpcgjax.losses.emd.auction import auction, auction_queue, best_columns, slack
from dpcgjax.losses.emd.bounds import Bracket
from dpcgjax.losses.emd.candidates import (
    Tiers,
    add_edges,
    guide_candidates,
    matched_candidates,
    padded_graph,
    padded_width,
    rank_matchings,
    tiers,
)
from dpcgjax.losses.emd.merged import merge, merged_bracket, worth_merging
from dpcgjax.losses.emd.options import CertifiedOptions
from dpcgjax.losses.emd.repair import (
    chain_rows,
    complete_permutation,
    shortest_path_completion,
)
from dpcgjax.losses.emd.sparse import coarse_guide

# the names the benchmarks time and the tests reach through this module
__all__ = [
    "Bracket",
    "Tiers",
    "add_edges",
    "auction",
    "auction_queue",
    "best_columns",
    "certified_batch",
    "certified_pair",
    "chain_rows",
    "coarse_guide",
    "complete_permutation",
    "guide_candidates",
    "matched_candidates",
    "padded_graph",
    "padded_width",
    "rank_matchings",
    "shortest_path_completion",
    "slack",
    "tiers",
    "warn_if_wide",
]


@dataclass(frozen=True)
class Pair:
    """One centred pair and the constants of its search: x, y [N, 3] float64 (x64, y64) and
    float32 on the device (xj, yj), the tree of y, span (an increment above any cost), the
    auction's smallest eps (floor), its tail and queue sizes."""

    x64: np.ndarray
    y64: np.ndarray
    xj: jnp.ndarray
    yj: jnp.ndarray
    tree_y: cKDTree
    span: float
    floor: float
    tail: jnp.ndarray
    queue: int
    width: int


@dataclass(frozen=True)
class Search:
    """The state between steps: the graph on the host (idx, cost) and the device (graph),
    the auction's prices and assignment (person, -1: unassigned), its eps, the slack and best
    candidate value of each row (row_slack, best, host float64), and the bracket so far with
    the permutation and prices that give it."""

    idx: np.ndarray
    cost: np.ndarray
    graph: Tiers
    price: jnp.ndarray
    person: jnp.ndarray
    eps: float
    row_slack: np.ndarray | None = None
    best: np.ndarray | None = None
    lower: float = -np.inf
    upper: float = np.inf
    perm: np.ndarray | None = None
    dual: np.ndarray | None = None


def start(x: np.ndarray, y: np.ndarray, opts: CertifiedOptions) -> tuple[Pair, Search]:
    """The first candidate graph (with the rank matchings, so that it holds a perfect
    matching whatever the candidates: a blob's kNN graph may have none) and the coarse
    Sinkhorn's column potential as the starting prices."""
    n = x.shape[0]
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
    ranks = rank_matchings(x64, y64)
    rows = np.concatenate([rows, np.tile(np.arange(n), len(ranks))])
    cols = np.concatenate([cols, np.concatenate(ranks)])
    span = float(np.linalg.norm(np.ptp(np.concatenate([x64, y64]), axis=0))) + 1.0
    tail = int(opts.auction_tail * n)
    pair = Pair(
        x64,
        y64,
        xj,
        yj,
        cKDTree(y64),
        span,
        opts.auction_eps_end * span,
        jnp.int32(tail),
        max(16, min(64, 1 << int(tail).bit_length())),  # the last phase: at most 64 bid
        min(n, opts.auction_width),
    )
    idx, cost = padded_graph(x64, y64, rows, cols, n)
    state = Search(
        idx,
        cost,
        tiers(idx, cost, opts.auction_split),
        -jnp.asarray(guide[1], jnp.float32),
        jnp.full(n, -1, jnp.int32),
        opts.auction_eps_start * span,
    )
    return pair, state


def _slack(s: Search, price=None, person=None):
    price = s.price if price is None else price
    out = slack(s.graph, price, s.person if person is None else person)
    return tuple(np.asarray(a, np.float64) for a in out)


def run_phases(pair: Pair, s: Search, opts: CertifiedOptions) -> Search:
    """Epsilon scaling, each phase warm-started from the rows still eps-slack, down to an eps
    that costs at most half the gap budget (the assignment is then eps-optimal); the last
    phase's last rows displace one row at a time, so they bid from a queue."""
    eps, person, price = s.eps, s.person, s.price
    while True:
        bid = (jnp.float32(eps), jnp.float32(pair.span))  # the increment, a lone edge's
        person, price, _ = auction(
            s.graph, price, person, *bid, pair.tail, opts.auction_iters, pair.width
        )
        row_slack, best, own = _slack(s, price, person)
        est = own[np.isfinite(own)].mean()
        if not np.isfinite(est):
            est = 0.0
        if eps <= max(pair.floor, 0.5 * opts.gap * est):
            last = (opts.auction_final_iters, pair.queue)
            person, price, _ = auction_queue(s.graph, price, person, *bid, *last)
            row_slack, best, _ = _slack(s, price, person)
            return replace(s, eps=eps, person=person, price=price, row_slack=row_slack, best=best)
        eps = max(0.25 * eps, pair.floor)
        person = jnp.where(jnp.asarray(row_slack <= eps), person, -1)


def repair(pair: Pair, s: Search, opts: CertifiedOptions) -> tuple[Search, np.ndarray]:
    """The auction's assignment completed to a permutation on the host -> (state, perm).
    With path_repair the graph's eps-optimal completion, whose prices are tight with it, so
    the full pass bounds from the graph's own optimum."""
    person_h = np.asarray(s.person)
    if opts.path_repair:
        perm, tight = shortest_path_completion(
            s.idx, s.cost, np.asarray(s.price, np.float64), person_h, tol=s.eps
        )
        s = replace(s, price=jnp.asarray(tight, jnp.float32), person=jnp.asarray(perm, jnp.int32))
        row_slack, best, _ = _slack(s)
        return replace(s, row_slack=row_slack, best=best), perm
    chains = None
    if opts.chain_repair and (person_h < 0).any():
        chains = chain_rows(s.idx, s.cost, np.asarray(s.price, np.float64), person_h)
    return s, complete_permutation(pair.x64, pair.y64, person_h, (s.idx, s.cost), chains=chains)


def bound(pair: Pair, s: Search, perm: np.ndarray, last: bool, opts: CertifiedOptions):
    """The permutation's cost above and the full pass's dual below: f_i = min_j (C_ij + p_j)
    over all pairs, and near the target (or in the last round) the columns' side g_j = min_i
    (C_ij - f_i) >= -p_j, whose feasible (f, g) bounds higher (a second full pass).
    -> (state with the best bracket, f [N] float64, arg [N] (each row's best column), the
    round's record for the trace)."""
    up = float(np.linalg.norm(pair.x64 - pair.y64[perm], axis=1).mean())
    if up < s.upper:
        s = replace(s, upper=up, perm=perm)
    f, arg = (np.asarray(a) for a in best_columns(pair.xj, pair.yj, s.price))
    price64 = np.asarray(s.price, np.float64)
    low = float(f.astype(np.float64).mean() - price64.mean())
    one_sided, g = low, None
    if last or s.upper - low <= opts.second_pass * opts.gap * s.upper:
        g = np.asarray(best_columns(pair.yj, pair.xj, -f)[0])
        low = float(f.astype(np.float64).mean() + g.astype(np.float64).mean())
    if low > s.lower:
        s = replace(s, lower=low, dual=np.asarray(s.price) if g is None else -g)
    f = f.astype(np.float64)
    record = dict(
        eps=s.eps,
        lower=low,
        upper=up,
        graph=float(s.best.mean() - price64.mean()),
        one_sided=one_sided,
        left=int(np.sum(np.asarray(s.person) < 0)),
        violated=int(np.sum(f < s.best - s.eps)),
        width=s.idx.shape[1],
    )
    return s, f, arg, record


def grow(pair: Pair, s: Search, f, arg, opts: CertifiedOptions) -> Search | None:
    """Column generation: rows whose best column over all pairs is no candidate get it and
    the columns nearest it (the reduced cost C_ij + p_j varies slowly from one column to its
    neighbours; one edge per row per pass made many passes) and bid again. -> the next
    state, or None when nothing is left to add and eps is at its floor."""
    eps, row_slack = s.eps, s.row_slack
    new = f < s.best - eps
    if new.any():
        n = len(f)
        near = pair.tree_y.query(pair.y64[arg[new]], min(n, opts.k_grow + 1))[1]
        near = np.column_stack([arg[new], near.reshape(len(near), -1)])
        add_r, add_c = np.repeat(np.flatnonzero(new), near.shape[1]), near.ravel()
        idx, cost = add_edges(s.idx, s.cost, pair.x64, pair.y64, add_r, add_c)
        person = jnp.where(jnp.asarray(new), -1, s.person)
        # Their bids displace rows along long chains: at a small eps each step of such a
        # chain is a round, so the eps rises again (warm) and falls by 4 per phase.
        eps = min(16 * eps, opts.auction_eps_start * pair.span)
        s = replace(s, idx=idx, cost=cost, graph=tiers(idx, cost, opts.auction_split))
        s = replace(s, person=person)
    elif eps > pair.floor:
        eps = max(0.25 * eps, pair.floor)
    else:
        return None
    return replace(s, eps=eps, person=jnp.where(jnp.asarray(row_slack <= eps), s.person, -1))


def certified_pair(
    x: np.ndarray, y: np.ndarray, opts: CertifiedOptions, trace: list | None = None
) -> Bracket:
    """The certified bracket of one pair of centred clouds x, y: [N, 3] (see the module).

    With a list as `trace`, one dict per round is appended to it (eps, bounds, edges added,
    rows left to the exact repair): the benchmarks read it. Clouds that repeat points are
    solved exactly through their merged points (`merged`) where that problem is small."""
    mx, my = merge(x), merge(y)
    if worth_merging(mx, my, x.shape[0], opts.merged_max):
        out = merged_bracket(x, y, mx, my)
        if out is not None:
            return out
    pair, s = start(x, y, opts)
    done = 0
    for rnd in range(opts.rounds):
        done = rnd + 1
        s = run_phases(pair, s, opts)
        s, perm = repair(pair, s, opts)
        s, f, arg, record = bound(pair, s, perm, rnd == opts.rounds - 1, opts)
        if trace is not None:
            trace.append(record)
        if s.upper - s.lower <= opts.gap * s.upper:
            break
        grown = grow(pair, s, f, arg, opts)
        if grown is None:
            break
        s = grown
    return Bracket(min(s.lower, s.upper), s.upper, s.perm, s.dual, done)


def certified_batch(x, y, opts: CertifiedOptions):
    """`certified_pair` over a batch x, y: [B, N, 3] (concrete) -> (value, lower, upper,
    brackets): each [B] float32, the value the upper bound (the cost of a real matching),
    rounded up so that lower <= value = upper holds in float32 as well, and each pair's
    `Bracket` (float64 bounds, permutation, prices)."""
    from tqdm.auto import tqdm

    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    show = opts.progress if opts.progress is not None else x.shape[1] >= 8192
    brackets = []
    for b in tqdm(range(x.shape[0]), desc="emd", disable=not show, leave=False):
        c = np.concatenate([x[b], y[b]]).astype(np.float64).mean(axis=0)
        brackets.append(certified_pair(x[b] - c, y[b] - c, opts))
    lower, upper = [br.lower for br in brackets], [br.upper for br in brackets]
    warn_if_wide(np.asarray(lower), np.asarray(upper), opts.gap, opts.rounds)
    lower = jnp.asarray(np.nextafter(np.float32(lower), np.float32(-np.inf)))
    upper = jnp.asarray(np.nextafter(np.float32(upper), np.float32(np.inf)))
    return upper, lower, upper, brackets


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
            stacklevel=5,
        )
