"""Geometry and kernels: every Sinkhorn quantity is a reduction over one axis of a function of
the cost C_ij = ||a_i - b_j||, computed densely or block by block (never N x N in memory)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from dpcgjax.losses.checks import blocks

# ----------------------------------------------------------------------------- geometry


def pairwise_dist(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Euclidean distances a: [M, 3], b: [K, 3] -> [M, K], from coordinate differences (exact;
    used where a cost is built once and reused, as in the dense Sinkhorn)."""
    d = a[:, None, :] - b[None, :, :]
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def dist_block(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Distances of a block by |a|^2 + |b|^2 - 2ab: a [T, 3], b [Tc, 3] -> [T, Tc].

    A matmul rather than differences (it runs at matmul speed); the caller centres the clouds,
    which keeps the float32 cancellation error small except near 0.
    """
    d2 = jnp.sum(a * a, axis=1)[:, None] + jnp.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)
    return jnp.sqrt(jnp.maximum(d2, 0.0))


def diameter(x: jnp.ndarray, y: jnp.ndarray) -> jnp.ndarray:
    """Bounding-box diagonal of both clouds x, y: [N, 3] -> scalar (the scale of epsilon)."""
    both = jnp.concatenate([x, y], axis=0)
    span = both.max(axis=0) - both.min(axis=0)
    return jnp.maximum(jnp.sqrt(jnp.sum(span * span)), 1e-12)


def blockwise(a, b, rows, cols, step, init, tiles: tuple[int, int]):
    """Reduces a function of the cost C = dist(a, b) over the columns, block by block.

    Row blocks go through `lax.map` and column blocks through a `lax.scan`, so memory holds
    one [T, Tc] block and never [M, K]; with tiles >= (M, K) it is one dense pass.

    Args:
      a: [M, 3] rows cloud; b: [K, 3] columns cloud.
      rows: pytree of [M, ...] per-row data; cols: pytree of [K, ...] per-column data.
      step: (carry, cost [T, Tc], a_blk, b_blk, rows_blk, cols_blk, valid [Tc]) -> carry,
        where `valid` is False on padded columns.
      init: T -> the carry of a row block.
      tiles: (T, Tc).
    Returns:
      the final carries, pytree of [M, ...].
    """
    m, k = a.shape[0], b.shape[0]
    tr, tc = min(tiles[0], m), min(tiles[1], k)
    tree = jax.tree_util.tree_map
    col_blocks = (
        blocks(b, tc, 0.0),
        tree(lambda c: blocks(c, tc, 0), cols),
        blocks(jnp.ones(k, bool), tc, False),
    )

    def row_block(args):
        a_blk, r_blk = args

        def body(carry, xs):
            b_c, c_c, v_c = xs
            return step(carry, dist_block(a_blk, b_c), a_blk, b_c, r_blk, c_c, v_c), None

        return lax.scan(body, init(a_blk.shape[0]), col_blocks)[0]

    out = lax.map(row_block, (blocks(a, tr, 0.0), tree(lambda r: blocks(r, tr, 0), rows)))
    return tree(lambda o: o.reshape((-1,) + o.shape[2:])[:m], out)


# ----------------------------------------------------------------------------- kernels
#
# Every Sinkhorn quantity is a reduction over one axis of a function of C_ij. A kernel takes
# the rows cloud a: [M, 3], the columns cloud b: [K, 3] and potentials and reduces over the
# columns; the transposed reduction is the same call with the clouds swapped.


def lse_rows(z: jnp.ndarray) -> jnp.ndarray:
    """Stable log-sum-exp over axis 1 of z: [M, K] -> [M]."""
    m = lax.stop_gradient(z.max(axis=1))
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    return m + jnp.log(jnp.sum(jnp.exp(z - m[:, None]), axis=1))


def softmin_dense(cost: jnp.ndarray, pot_b: jnp.ndarray, eps) -> jnp.ndarray:
    """Sinkhorn update -eps log( 1/K sum_j exp((pot_b_j - C_ij) / eps) ).

    Args:
      cost: [M, K] cost C; pot_b: [K] column potential; eps: scalar temperature.
    Returns:
      [M] row potential (uniform weights 1/K on the columns).
    """
    return -eps * lse_rows((pot_b[None, :] - cost) / eps) + eps * math.log(cost.shape[1])


def softmin(a, b, pot_b, eps, tiles) -> jnp.ndarray:
    """`softmin_dense` on C = dist(a, b) by an online log-sum-exp over column blocks (a
    running max and a rescaled running sum). a [M, 3], b [K, 3], pot_b [K] -> [M]."""

    def step(carry, cost, a_blk, b_blk, r, p, valid):
        run_max, run_sum = carry
        z = jnp.where(valid[None, :], (p[None, :] - cost) / eps, -jnp.inf)
        new_max = jnp.maximum(run_max, z.max(axis=1))
        run_sum = run_sum * jnp.exp(run_max - new_max) + jnp.sum(
            jnp.exp(z - new_max[:, None]), axis=1
        )
        return new_max, run_sum

    init = lambda t: (jnp.full((t,), -jnp.inf, a.dtype), jnp.zeros((t,), a.dtype))
    run_max, run_sum = blockwise(a, b, (), pot_b, step, init, tiles)
    return -eps * (run_max + jnp.log(run_sum)) + eps * math.log(b.shape[0])


def hardmin(a, b, pot_b, tiles) -> jnp.ndarray:
    """The c-transform min_j (C_ij - pot_b_j) on C = dist(a, b): [M, 3], [K, 3], [K] -> [M]."""

    def step(run_min, cost, a_blk, b_blk, r, p, valid):
        return jnp.minimum(
            run_min, jnp.where(valid[None, :], cost - p[None, :], jnp.inf).min(axis=1)
        )

    return blockwise(a, b, (), pot_b, step, lambda t: jnp.full((t,), jnp.inf, a.dtype), tiles)


def plan_grad(a, b, pot_a, pot_b, eps, tiles) -> jnp.ndarray:
    """Envelope-theorem gradient of the entropic OT value w.r.t. the rows cloud.

    d OT_eps / d a_i = sum_j P_ij (a_i - b_j) / ||a_i - b_j||, with the plan
    P_ij = exp((f_i + g_j - C_ij) / eps) / (M K) of the given potentials: eq. 7's cost
    differentiated at the fixed (optimal) plan.

    Args:
      a: [M, 3]; b: [K, 3]; pot_a: [M]; pot_b: [K]; eps: scalar; tiles: block shape.
    Returns:
      [M, 3] gradient.
    """
    scale = 1.0 / (a.shape[0] * b.shape[0])

    def step(acc, cost, a_blk, b_blk, f, g, valid):
        w = jnp.exp((f[:, None] + g[None, :] - cost) / eps) * scale
        # |a - b| has gradient 0 (a subgradient) at a = b; the floor keeps w finite there.
        w = jnp.where(valid[None, :], w / jnp.maximum(cost, 1e-9), 0.0)
        return acc + a_blk * jnp.sum(w, axis=1, keepdims=True) - w @ b_blk

    return blockwise(a, b, pot_a, pot_b, step, lambda t: jnp.zeros((t, 3), a.dtype), tiles)


def plan_cost(a, b, pot_a, pot_b, eps, tiles) -> jnp.ndarray:
    """sum_ij P_ij C_ij for the plan of (pot_a, pot_b) -> scalar."""
    scale = 1.0 / (a.shape[0] * b.shape[0])

    def step(acc, cost, a_blk, b_blk, f, g, valid):
        w = jnp.where(valid[None, :], jnp.exp((f[:, None] + g[None, :] - cost) / eps) * scale, 0.0)
        return acc + jnp.sum(w * cost, axis=1)

    return blockwise(a, b, pot_a, pot_b, step, lambda t: jnp.zeros((t,), a.dtype), tiles).sum()


def bilinear_cost(a, b, u, v, tiles) -> jnp.ndarray:
    """u^T C v for C = dist(a, b), u: [M], v: [K] -> scalar."""

    def step(acc, cost, a_blk, b_blk, r, c, valid):
        return acc + jnp.sum(jnp.where(valid[None, :], cost * c[None, :], 0.0), axis=1)

    return jnp.dot(u, blockwise(a, b, (), v, step, lambda t: jnp.zeros((t,), a.dtype), tiles))
