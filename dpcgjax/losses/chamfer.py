"""Chamfer distance (paper eq. 8) with an exact, memory-bounded nearest-neighbour search.

Only the argmin needs the N x M search. The indices come from a non-differentiable search
(a host `scipy.spatial.cKDTree`, or a tiled brute-force pass in JAX), and the distances are
recomputed exactly from the gathered neighbours, so gradients flow to both clouds through the
gather and reverse mode keeps O(B (N + M)) memory, never the N x M matrix.

Variants, as the field implements them, with d1 the squared nearest distances from x to y and
d2 those from y to x:

    "paper": mean(sqrt d1) + mean(sqrt d2)           (DPCG-Net eq. 8)
    "l1":    (mean(sqrt d1) + mean(sqrt d2)) / 2     (PCN / PoinTr CD-L1)
    "l2":    mean(d1) + mean(d2)                     (PoinTr / GRNet / TopNet CD-L2)
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from dpcgjax import hostcall
from dpcgjax.losses.checks import blocks, check_batches, check_cloud, check_finite, is_concrete

VARIANTS = ("paper", "l1", "l2")
BACKENDS = ("auto", "kdtree", "brute")

# Shape of one distance tile of the brute-force search, (rows, entries). A CPU wants a tile that
# stays in cache (128 x 1024 float32, 512 KB: an L2); accelerators want big tiles to fill the
# device.
_TILE = {"cpu": (128, 1 << 17)}
_TILE_ACCEL = (1024, 1 << 25)


# ----------------------------------------------------------------------------- validation


def _check_mask(name: str, mask, cloud: jnp.ndarray) -> jnp.ndarray | None:
    if mask is None:
        return None
    concrete = is_concrete(mask)
    mask = np.asarray(mask) if concrete else mask
    if mask.shape != cloud.shape[:2]:
        raise ValueError(
            f"{name} must have shape {tuple(cloud.shape[:2])} ([B, N] of its cloud), "
            f"got {tuple(mask.shape)}"
        )
    mask = mask.astype(bool)
    if concrete and not bool(mask.any(axis=1).all()):
        raise ValueError(
            f"{name} leaves a cloud with no valid points; every cloud needs at least one"
        )
    return jnp.asarray(mask)


def validate_pair(x, y, x_mask=None, y_mask=None):
    """Checks a pair of batched clouds at the user boundary; returns them as jnp arrays.

    Shape checks always run; NaN/inf and all-masked checks run only on concrete (non-traced)
    inputs, so calling inside jit stays free of host syncs.

    Raises:
      ValueError: wrong rank, last dim not 3, batch sizes differ, an empty cloud, a mask of the
        wrong shape or one that masks out a whole cloud, NaN or inf coordinates of a valid
        point (padding may hold anything).
    """
    x, y = check_cloud("x", x, finite=False), check_cloud("y", y, finite=False)
    check_batches(x, y)
    x_mask, y_mask = _check_mask("x_mask", x_mask, x), _check_mask("y_mask", y_mask, y)
    check_finite("x", x, x_mask)
    check_finite("y", y, y_mask)
    return x, y, x_mask, y_mask


def _resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        # cKDTree on the host wins on CPU; on an accelerator the host round trip would not.
        return "kdtree" if jax.default_backend() == "cpu" else "brute"
    return backend


# ----------------------------------------------------------------------------- kNN search


def _kdtree_host(x, y, xm, ym):
    """Host side of the kd-tree search; any leading dims (vmap adds them) are looped over.

    Args:
      x: [..., N, 3], y: [..., M, 3], xm: [..., N] bool, ym: [..., M] bool, all same leading dims.

    Returns:
      (idx_xy [..., N] int32 into y, idx_yx [..., M] int32 into x).
    """
    x, y, xm, ym = (np.asarray(a) for a in (x, y, xm, ym))
    lead = x.shape[:-2]
    x, y = x.reshape(-1, *x.shape[-2:]), y.reshape(-1, *y.shape[-2:])
    xm, ym = xm.reshape(-1, xm.shape[-1]), ym.reshape(-1, ym.shape[-1])
    idx_xy = np.zeros(xm.shape, np.int32)
    idx_yx = np.zeros(ym.shape, np.int32)
    for b in range(x.shape[0]):
        idx_xy[b] = _tree_query(y[b], ym[b], x[b])
        idx_yx[b] = _tree_query(x[b], xm[b], y[b])
    return idx_xy.reshape(*lead, -1), idx_yx.reshape(*lead, -1)


def _tree_query(points: np.ndarray, valid: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index into `points` (among the valid ones) of each query's nearest point."""
    keep = np.flatnonzero(valid)
    if keep.size == 0:  # only reachable inside jit; the mean over no points is NaN anyway
        return np.zeros(len(queries), np.int32)
    all_valid = keep.size == len(points)
    # NaN/inf only reach here inside jit; any index will do, the distances come out NaN.
    points = np.nan_to_num(points, posinf=0.0, neginf=0.0)
    queries = np.nan_to_num(queries, posinf=0.0, neginf=0.0)
    tree = cKDTree(points if all_valid else points[keep])
    _, i = tree.query(queries, k=1, workers=-1)
    return (i if all_valid else keep[i]).astype(np.int32)


def _knn_kdtree(x, y, xm, ym):
    b, n, m = x.shape[0], x.shape[1], y.shape[1]
    out = (jax.ShapeDtypeStruct((b, n), jnp.int32), jax.ShapeDtypeStruct((b, m), jnp.int32))
    return hostcall.pure_callback(_kdtree_host, out, x, y, xm, ym, vmap_method="broadcast_all")


def _tile_shape(n: int, m: int) -> tuple[int, int]:
    """(rows, cols) of one distance tile, no bigger than the [n, m] pair."""
    rows, elems = _TILE.get(jax.default_backend(), _TILE_ACCEL)
    return min(n, rows), min(m, max(elems // rows, 1))


def _blocks(a, valid, size: int):
    """Split a: [K, 3] and valid: [K] into [K / size, size, ...] blocks; padding is invalid."""
    starts = jnp.arange(-(-a.shape[0] // size), dtype=jnp.int32) * size
    return blocks(a, size, 0.0), blocks(valid, size, False), starts


def _first_min_index(d, d_min, axis: int):
    """First index along `axis` where d equals its min d_min.

    A where + integer min vectorises; XLA's variadic argmin reduce on CPU does not.
    """
    iota = jax.lax.broadcasted_iota(jnp.int32, d.shape, axis)
    return jnp.min(jnp.where(d <= jnp.expand_dims(d_min, axis), iota, d.shape[axis]), axis=axis)


def _merge_min(best_d, best_i, d, i):
    """Running (min, argmin): keep the earlier winner on ties."""
    better = d < best_d
    return jnp.where(better, d, best_d), jnp.where(better, i, best_i)


def _knn_brute_pair(x, y, xm, ym):
    """Both-direction nearest indices for one pair in one tiled pass.

    Row blocks of x (outer scan) meet column blocks of y (inner scan); each [rows, cols] tile
    updates a running min/argmin of its rows over y and of its columns over x, so only one
    small tile is ever alive and each distance is computed once.

    Args:
      x: [N, 3], y: [M, 3], xm: [N] bool, ym: [M] bool.

    Returns:
      (idx_xy [N] int32, idx_yx [M] int32).
    """
    n, m = x.shape[0], y.shape[0]
    rows, cols = _tile_shape(n, m)
    xb, xmb, xstarts = _blocks(x, xm, rows)
    yb, ymb, ystarts = _blocks(y, ym, cols)
    yb = jnp.swapaxes(yb, 1, 2)  # [blocks, 3, cols]: contiguous coordinate rows vectorise
    inf = jnp.array(jnp.inf, x.dtype)

    def tile(xs, xms, ys, yms):
        # Exact per-coordinate differences, not |x|^2+|y|^2-2xy (which loses float32
        # precision on near ties); written out per axis so XLA fuses it into one loop.
        d = sum((xs[:, k : k + 1] - ys[k][None, :]) ** 2 for k in range(3))  # [rows, cols]
        dr = jnp.where(yms[None, :], d, inf)
        dc = jnp.where(xms[:, None], d, inf)
        row_d, col_d = jnp.min(dr, axis=1), jnp.min(dc, axis=0)
        return row_d, _first_min_index(dr, row_d, 1), col_d, _first_min_index(dc, col_d, 0)

    def row_block(col_best, xin):
        xs, xms, xstart = xin

        def col_block(row_best, yin):
            ys, yms, ystart = yin
            row_d, row_i, col_d, col_i = tile(xs, xms, ys, yms)
            return _merge_min(*row_best, row_d, row_i + ystart), (col_d, col_i + xstart)

        row_init = (jnp.full((rows,), inf), jnp.zeros((rows,), jnp.int32))
        (_, row_i), (col_d, col_i) = jax.lax.scan(col_block, row_init, (yb, ymb, ystarts))
        return _merge_min(*col_best, col_d.reshape(-1), col_i.reshape(-1)), row_i

    m_pad = yb.shape[0] * cols
    col_init = (jnp.full((m_pad,), inf), jnp.zeros((m_pad,), jnp.int32))
    (_, idx_yx), idx_xy = jax.lax.scan(row_block, col_init, (xb, xmb, xstarts))
    return idx_xy.reshape(-1)[:n], idx_yx[:m]


def _knn_brute(x, y, xm, ym):
    # lax.map, not vmap: one pair's tile at a time keeps memory independent of B.
    return jax.lax.map(lambda a: _knn_brute_pair(*a), (x, y, xm, ym))


def _nearest_indices(x, y, x_mask, y_mask, backend: str):
    x, y = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)  # integer output: no gradient
    xm = jnp.ones(x.shape[:2], bool) if x_mask is None else x_mask
    ym = jnp.ones(y.shape[:2], bool) if y_mask is None else y_mask
    search = _knn_kdtree if _resolve_backend(backend) == "kdtree" else _knn_brute
    return search(x, y, xm, ym)


def nearest_indices(x, y, *, x_mask=None, y_mask=None, backend: str = "auto"):
    """Exact nearest-neighbour indices in both directions (no gradient).

    Args:
      x: [B, N, 3] points; y: [B, M, 3] points.
      x_mask: optional [B, N] bool, False marks padding (never a neighbour).
      y_mask: optional [B, M] bool, likewise.
      backend: "kdtree" (host cKDTree via pure_callback), "brute" (tiled JAX search) or
        "auto" (kdtree on CPU, brute on accelerators).

    Returns:
      (idx_xy [B, N] int32: nearest valid y of each x, idx_yx [B, M] int32: nearest valid x
      of each y). Entries of padding points are arbitrary.
    """
    x, y, x_mask, y_mask = validate_pair(x, y, x_mask, y_mask)
    idx_xy, idx_yx = _nearest_indices(x, y, x_mask, y_mask, backend)
    chex.assert_shape(idx_xy, x.shape[:2])
    chex.assert_shape(idx_yx, y.shape[:2])
    return idx_xy, idx_yx


# ----------------------------------------------------------------------------- distances


def _gathered_sq_dists(x, y, idx):
    """|x_i - y_idx[i]|^2, recomputed exactly from the gathered neighbours: [B, N]."""
    nearest = jnp.take_along_axis(y, idx[..., None], axis=1)
    return jnp.sum((x - nearest) ** 2, axis=-1)


def _nearest_sq_dists(x, y, x_mask, y_mask, backend):
    idx_xy, idx_yx = _nearest_indices(x, y, x_mask, y_mask, backend)
    return _gathered_sq_dists(x, y, idx_xy), _gathered_sq_dists(y, x, idx_yx)


def nearest_sq_dists(x, y, *, x_mask=None, y_mask=None, backend: str = "auto"):
    """Squared nearest distances in both directions, differentiable w.r.t. x and y.

    Args:
      x: [B, N, 3]; y: [B, M, 3]; x_mask: optional [B, N] bool; y_mask: optional [B, M] bool.
      backend: see `nearest_indices`.

    Returns:
      (d1 [B, N]: squared distance of each x to its nearest valid y,
       d2 [B, M]: squared distance of each y to its nearest valid x).
    """
    x, y, x_mask, y_mask = validate_pair(x, y, x_mask, y_mask)
    d1, d2 = _nearest_sq_dists(x, y, x_mask, y_mask, backend)
    chex.assert_shape(d1, x.shape[:2])
    chex.assert_shape(d2, y.shape[:2])
    return d1, d2


def safe_sqrt(d):
    """sqrt with a zero (sub)gradient at 0, where sqrt's derivative is infinite; NaN stays NaN."""
    pos = d > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d, 1.0)), jnp.where(jnp.isnan(d), d, 0.0))


def masked_mean(v, mask):
    """Mean over the last axis of v: [B, N], counting only mask: [B, N] (None: all)."""
    if mask is None:
        return jnp.mean(v, axis=-1)
    return jnp.sum(jnp.where(mask, v, 0.0), axis=-1) / jnp.sum(mask, axis=-1)


@functools.partial(jax.jit, static_argnames=("variant", "backend"))
def _chamfer(x, y, x_mask, y_mask, variant, backend):
    # Padding counts for nothing, whatever it holds: zeroed, NaN padding cannot reach the
    # value or (through 0 * NaN) the gradient of the points it was gathered with.
    x = x if x_mask is None else jnp.where(x_mask[..., None], x, 0.0)
    y = y if y_mask is None else jnp.where(y_mask[..., None], y, 0.0)
    d1, d2 = _nearest_sq_dists(x, y, x_mask, y_mask, backend)
    if variant == "l2":
        return masked_mean(d1, x_mask) + masked_mean(d2, y_mask)
    total = masked_mean(safe_sqrt(d1), x_mask) + masked_mean(safe_sqrt(d2), y_mask)
    return total / 2 if variant == "l1" else total


def chamfer(x, y, variant: str = "paper", *, x_mask=None, y_mask=None, backend: str = "auto"):
    """Chamfer distance between batched clouds, paper eq. (8) and the field's CD-L1/CD-L2.

    With d1 the squared nearest distances from x to y and d2 from y to x:
    "paper" = mean(sqrt d1) + mean(sqrt d2) (eq. 8); "l1" = that / 2 (PCN / PoinTr CD-L1);
    "l2" = mean(d1) + mean(d2) (CD-L2). Means run over valid (unmasked) points only.

    Differentiable w.r.t. x and y, jit- and vmap-safe; memory O(B (N + M)) plus one search
    tile, never the [B, N, M] matrix.

    Args:
      x: [B, N, 3] points.
      y: [B, M, 3] points (M may differ from N).
      variant: "paper", "l1" or "l2".
      x_mask: optional [B, N] bool; False marks padding, excluded from both directions.
      y_mask: optional [B, M] bool, likewise.
      backend: "auto" (kdtree on CPU, brute on accelerators), "kdtree" or "brute".

    Returns:
      [B] chamfer distances.

    Raises:
      ValueError: bad variant or backend, or bad clouds/masks (see `validate_pair`).
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    x, y, x_mask, y_mask = validate_pair(x, y, x_mask, y_mask)
    out = _chamfer(x, y, x_mask, y_mask, variant, _resolve_backend(backend))
    chex.assert_shape(out, (x.shape[0],))
    return out
