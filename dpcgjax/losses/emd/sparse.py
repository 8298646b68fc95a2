"""The multiscale sparse Sinkhorn (kernel truncation), host orchestration of jitted stages."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.spatial import cKDTree

from dpcgjax.losses.checks import blocks
from dpcgjax.losses.emd.bounds import c_transform_bound, rounded_plan_bound
from dpcgjax.losses.emd.kernels import diameter, dist_block, lse_rows
from dpcgjax.losses.emd.options import GuideOptions, SparseOptions, geometric_schedule
from dpcgjax.losses.emd.sinkhorn import sinkhorn_potentials

# ----------------------------------------------------------------------------- sparse (multiscale)
#
# Kernel truncation. The optimal plan of two clouds that sample one surface lives on pairs
# that are close either in place (near pairs) or after the bulk motion (far pairs: a shift
# and a scale move every point ~0.1, past its few nearest neighbours at 16384 points). A
# coarse Sinkhorn on subsamples predicts that motion; the candidates of x_i are its k_near
# nearest y and the k_moved nearest y to its predicted destination (and symmetrically for
# y_j). A first sparse stage sharpens the prediction, the candidates are rebuilt from its
# plan, and a second stage anneals down to a small epsilon. The support is a guess, so the
# readout is the dense c-transform bound, which is certified whatever the support.


def _extend(a, b, pot_b, eps, tiles):
    """Softmin potential and barycentric destination of rows a [N, 3] against columns
    b [m, 3] with potential pot_b [m] -> ([N], [N, 3])."""

    def block(a_blk):
        z = (pot_b[None, :] - dist_block(a_blk, b)) / eps
        pot = -eps * lse_rows(z) + eps * math.log(b.shape[0])
        return pot, jax.nn.softmax(z, axis=1) @ b

    pot, dest = lax.map(block, blocks(a, tiles[0], 0.0))
    return pot.reshape(-1)[: a.shape[0]], dest.reshape(-1, 3)[: a.shape[0]]


@functools.partial(jax.jit, static_argnames=("opts",))
def coarse_guide(x, y, sub, opts: GuideOptions):
    """Coarse dense Sinkhorn on subsamples, extended to every point of one pair.

    Args:
      x, y: [N, 3]; sub: [m] int32 indices of the subsample (the same for both clouds).
    Returns:
      f0 [N], g0 [N]: the coarse potentials' c-transforms at the coarse epsilon, a warm start;
      tx [N, 3]: the predicted destination of each x_i in y (barycentric projection of the
      coarse plan); ty [N, 3]: that of each y_j in x.
    """
    xs, ys = x[sub], y[sub]
    sched = geometric_schedule(
        opts.eps_start, opts.coarse_eps, opts.eps_factor, opts.sweeps, opts.sweeps
    )
    fs, gs, eps_c = sinkhorn_potentials(xs, ys, sched, omega=opts.omega)
    tiles = (opts.tile_rows, opts.tile_cols)
    f0, tx = _extend(x, ys, gs, eps_c, tiles)
    g0, ty = _extend(y, xs, fs, eps_c, tiles)
    return f0, g0, tx, ty


def candidate_sets(x, y, tx, ty, k_near: int, k_moved: int, cap: int | None = None):
    """Host (numpy, cKDTree): the sparse support S of one pair, as padded row and column views.

    S is the union, over each x_i, of its k_near nearest y and the k_moved nearest y to tx_i,
    and the same from each y_j's side (nearest x to y_j and to ty_j).

    Args:
      x, y: [N, 3] clouds; tx, ty: [N, 3] predicted destinations.
      cap: most edges per row and per column (None: no limit).
    Returns:
      (ridx, rcost, cidx, ccost): ridx [N, K] int32 the columns of each row's edges (0 on
      padding), rcost [N, K] float32 their costs (inf on padding), and cidx, ccost the same
      per column. K is the largest degree rounded up to a multiple of 8.
    """
    x, y, tx, ty = (np.asarray(a, np.float64) for a in (x, y, tx, ty))
    n = x.shape[0]
    kn, km = min(k_near, n), min(k_moved, n)
    tree_y, tree_x = cKDTree(y), cKDTree(x)
    own = np.arange(n)
    pairs = [
        (own, tree_y.query(x, kn, workers=-1)[1]),
        (own, tree_y.query(tx, km, workers=-1)[1]) if km else None,
    ]
    pairs += [
        (tree_x.query(y, kn, workers=-1)[1], own),
        (tree_x.query(ty, km, workers=-1)[1], own) if km else None,
    ]
    rows, cols = [], []
    for p in filter(None, pairs):
        r, c = np.broadcast_arrays(p[0].reshape(n, -1), p[1].reshape(n, -1))
        rows.append(r.reshape(-1))
        cols.append(c.reshape(-1))
    r, c = unique_edges(np.concatenate(rows), np.concatenate(cols), n)
    cost = np.linalg.norm(x[r] - y[c], axis=1)
    if cap:
        # Hubs (a point that is many others' candidate) set the padded width: drop their
        # costliest edges, from both views so they describe one set, but keep every row's and
        # column's cheapest edge.
        order = np.argsort(cost, kind="stable")
        r, c, cost = r[order], c[order], cost[order]
        rank_r, rank_c = rank_within(r, n), rank_within(c, n)
        keep = ((rank_r < cap) & (rank_c < cap)) | (rank_r == 0) | (rank_c == 0)
        r, c, cost = r[keep], c[keep], cost[keep]
    width = 8 * -(-max(np.bincount(r, minlength=n).max(), np.bincount(c, minlength=n).max()) // 8)
    return padded_view(r, c, cost, n, width) + padded_view(c, r, cost, n, width)


def unique_edges(rows: np.ndarray, cols: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The distinct edges (rows, cols) [E] of an n x n graph, in row-major order -> [E'] int64
    each. Sorting the keys is several times faster than np.unique's hash on millions."""
    key = np.sort(np.asarray(rows, np.int64) * n + np.asarray(cols, np.int64))
    key = key[np.r_[True, key[1:] != key[:-1]]]
    return key // n, key % n


def rank_within(group: np.ndarray, n: int) -> np.ndarray:
    """Position of each element among those of its group, in the current order."""
    order = np.argsort(group, kind="stable")
    sorted_group = group[order]
    rank = np.empty(len(group), np.int64)
    rank[order] = np.arange(len(group)) - np.searchsorted(sorted_group, sorted_group)
    return rank


def padded_view(owner: np.ndarray, other: np.ndarray, cost: np.ndarray, n: int, width: int):
    """Edges grouped by owner into [n, width] arrays (index 0 and cost inf on padding)."""
    order = np.argsort(owner, kind="stable")
    owner, other, cost = owner[order], other[order], cost[order]
    slot = np.arange(len(owner)) - np.searchsorted(owner, owner)
    idx = np.zeros((n, width), np.int32)
    val = np.full((n, width), np.inf, np.float32)
    idx[owner, slot] = other
    val[owner, slot] = cost
    return idx, val


def softmin_sparse(cost, idx, pot_b, eps) -> jnp.ndarray:
    """`softmin_dense` restricted to a padded sparse support.

    Args:
      cost: [N, K] costs of each row's candidate columns (inf on padding).
      idx: [N, K] int32 candidate columns; pot_b: [N] column potential; eps: scalar.
    Returns:
      [N] row potential (weights 1/N on the columns).
    """
    return -eps * lse_rows((pot_b[idx] - cost) / eps) + eps * math.log(pot_b.shape[0])


def sparse_sinkhorn(sets, f, g, eps_abs, omega: float):
    """Over-relaxed Sinkhorn on the sparse support, one sweep per entry of eps_abs [T]
    (absolute epsilons), from (f, g) [N] each; the last updates are plain. -> (f, g)."""
    ridx, rcost, cidx, ccost = sets

    def sweep(carry, eps):
        f, g = carry
        f = (1 - omega) * f + omega * softmin_sparse(rcost, ridx, g, eps)
        g = (1 - omega) * g + omega * softmin_sparse(ccost, cidx, f, eps)
        return (f, g), None

    (f, g), _ = lax.scan(sweep, (f, g), eps_abs[:-1])
    f = softmin_sparse(rcost, ridx, g, eps_abs[-1])
    return f, softmin_sparse(ccost, cidx, f, eps_abs[-1])


def sparse_targets(sets, x, y, f, g, eps):
    """Barycentric destinations of the sparse plan of (f, g): where each x_i's mass goes in
    y, tx [N, 3], and where each y_j's comes from in x, ty [N, 3]."""
    ridx, rcost, cidx, ccost = sets
    wr = jax.nn.softmax((g[ridx] - rcost) / eps, axis=1)
    wc = jax.nn.softmax((f[cidx] - ccost) / eps, axis=1)
    return jnp.einsum("nk,nkd->nd", wr, y[ridx]), jnp.einsum("nk,nkd->nd", wc, x[cidx])


@functools.partial(jax.jit, static_argnames=("omega",))
def _refine_stage(x, y, sets, f, g, sched, omega: float):
    """One sparse stage: anneal over sched (relative) and predict destinations."""
    eps = sched * diameter(x, y)
    f, g = sparse_sinkhorn(sets, f, g, eps, omega)
    tx, ty = sparse_targets(sets, x, y, f, g, eps[-1])
    return f, g, eps[-1], tx, ty


@functools.partial(jax.jit, static_argnames=("tiles", "with_upper"))
def _sparse_readout(x, y, sets, f, g, eps, tiles, with_upper: bool):
    """Dense certified lower bound and, optionally, the sparse plan's rounded upper bound."""
    lower = c_transform_bound(x, y, g, tiles)
    if not with_upper:
        return lower, jnp.nan
    ridx, rcost, cidx, ccost = sets
    n = x.shape[0]

    def plan_cost(f_, g_, e):
        w = jnp.exp((f_[:, None] + g_[ridx] - rcost) / e) / (n * n)
        return jnp.sum(jnp.where(jnp.isfinite(rcost), w * rcost, 0.0))

    upper = rounded_plan_bound(
        x,
        y,
        f,
        g,
        eps,
        tiles,
        row_lse=lambda g_, e: softmin_sparse(rcost, ridx, g_, e),
        col_lse=lambda f_, e: softmin_sparse(ccost, cidx, f_, e),
        plan_cost=plan_cost,
    )
    return lower, upper


def sparse_emd_pair(x, y, opts: SparseOptions, with_upper: bool = False):
    """The multiscale sparse solver on one pair (host orchestration of jitted stages).

    Args:
      x, y: [N, 3] centred clouds (numpy or jax, concrete).
    Returns:
      (lower, upper): the certified c-transform lower bound (the value) and the rounded
      sparse plan's cost (nan unless with_upper).
    """
    n = x.shape[0]
    x, y = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    # A fixed permutation: deterministic, and a subsample that ignores any input order.
    sub = jnp.asarray(np.random.default_rng(0).permutation(n)[: min(opts.coarse, n)], jnp.int32)
    f, g, tx, ty = coarse_guide(x, y, sub, opts)
    stage1 = geometric_schedule(
        opts.coarse_eps, opts.refine_mid, opts.eps_factor, opts.refine_sweeps, opts.refine_sweeps
    )
    stage2 = geometric_schedule(
        2 * opts.refine_mid, opts.refine_end, opts.eps_factor, opts.refine_sweeps, opts.refine_final
    )
    for sched in (stage1, stage2):
        sets = tuple(
            jnp.asarray(a)
            for a in candidate_sets(x, y, tx, ty, opts.k_near, opts.k_moved, opts.k_cap)
        )
        f, g, eps, tx, ty = _refine_stage(x, y, sets, f, g, jnp.asarray(sched), opts.omega)
    tiles = (opts.tile_rows, opts.tile_cols)
    lower, upper = _sparse_readout(x, y, sets, f, g, eps, tiles, with_upper)
    return float(lower), float(upper)


def show_progress(opts: SparseOptions, n: int) -> bool:
    return opts.progress if opts.progress is not None else n >= 8192


def sparse_batch(x, y, opts: SparseOptions, with_upper: bool):
    """Sparse solver over the pairs of a batch, with a progress bar on long work."""
    from tqdm.auto import tqdm

    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    lower, upper = [], []
    for b in tqdm(
        range(x.shape[0]), desc="emd", disable=not show_progress(opts, x.shape[1]), leave=False
    ):
        c = np.concatenate([x[b], y[b]]).mean(axis=0)
        lo, up = sparse_emd_pair(x[b] - c, y[b] - c, opts, with_upper)
        lower.append(lo)
        upper.append(up)
    lower = jnp.asarray(lower, jnp.float32)
    return lower, lower, jnp.asarray(upper, jnp.float32)
