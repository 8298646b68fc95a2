"""Certified readouts of any potentials: a c-transform lower bound and a rounded-plan upper
bound of eq. 7."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from dpcgjax.losses.emd.kernels import bilinear_cost, hardmin, softmin
from dpcgjax.losses.emd.kernels import plan_cost as full_plan_cost

# ----------------------------------------------------------------------------- readouts


class Bracket(NamedTuple):
    """A certified bracket of one pair: lower <= EMD <= upper, the permutation whose mean
    cost is upper (perm[i] is the y matched to x_i), column prices p whose dual
    mean_i min_j (C_ij + p_j) - mean_j p_j is at least lower (p = -g of the double
    c-transform, or the auction's own prices), and the rounds of column generation."""

    lower: float
    upper: float
    perm: np.ndarray
    price: np.ndarray
    rounds: int


def c_transform_bound(x, y, g, tiles) -> jnp.ndarray:
    """Certified lower bound on EMD from any column potential g.

    f_i = min_j (C_ij - g_j), g'_j = min_i (C_ij - f_i); then f_i + g'_j <= C_ij for all i, j,
    so LB = mean f + mean g' <= EMD (LP duality of eq. 7 with uniform weights 1/N).

    Args:
      x: [N, 3]; y: [N, 3]; g: [N]; tiles: block shape.
    Returns:
      scalar lower bound.
    """
    f = hardmin(x, y, g, tiles)
    return jnp.mean(f) + jnp.mean(hardmin(y, x, f, tiles))


def rounded_plan_bound(
    x, y, f, g, eps, tiles, *, row_lse=None, col_lse=None, plan_cost=None
) -> jnp.ndarray:
    """Certified upper bound: the cost of the plan of (f, g) rounded onto the marginals.

    Rows, then columns, are scaled down to mass at most 1/N, and the missing mass is spread
    as the rank-one err_r err_c^T / |err_r|_1 (Altschuler, Weed and Rigollet 2017, Alg. 2).
    The result is a feasible plan, so its cost is >= EMD. Scaling a row by s is adding
    eps log s to its potential, so every step is a softmin pass.

    Args:
      x, y: [N, 3]; f, g: [N]; eps: scalar; tiles: block shape.
      row_lse, col_lse, plan_cost: the passes on a restricted support (the sparse solver);
        default: the full cost.
    Returns:
      scalar upper bound.
    """
    n = x.shape[0]
    row_lse = row_lse or (lambda g_, e: softmin(x, y, g_, e, tiles))
    col_lse = col_lse or (lambda f_, e: softmin(y, x, f_, e, tiles))
    plan_cost = plan_cost or (lambda f_, g_, e: full_plan_cost(x, y, f_, g_, e, tiles))
    # Row sums of the plan are exp((f - softmin(g)) / eps) / N.
    f1 = f + jnp.minimum(0.0, row_lse(g, eps) - f)
    g_star = col_lse(f1, eps)
    g1 = g + jnp.minimum(0.0, g_star - g)
    err_r = (1.0 - jnp.exp((f1 - row_lse(g1, eps)) / eps)) / n
    err_c = (1.0 - jnp.exp((g1 - g_star) / eps)) / n
    err_r, err_c = jnp.maximum(err_r, 0.0), jnp.maximum(err_c, 0.0)
    spread = bilinear_cost(x, y, err_r, err_c, tiles) / jnp.maximum(err_r.sum(), 1e-30)
    return plan_cost(f1, g1, eps) + spread
