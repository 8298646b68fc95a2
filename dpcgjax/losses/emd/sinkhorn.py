"""Log-domain Sinkhorn with epsilon scaling, the entropic training loss (envelope-theorem
gradient) and the batched dense/tiled Sinkhorn EMD."""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dpcgjax.losses.emd.bounds import c_transform_bound, rounded_plan_bound
from dpcgjax.losses.emd.kernels import diameter, pairwise_dist, plan_grad, softmin, softmin_dense
from dpcgjax.losses.emd.options import PRESETS, SinkhornOptions, eps_schedule

# ----------------------------------------------------------------------------- Sinkhorn


class Potentials(NamedTuple):
    """Sinkhorn's dual potentials of one pair: f [N] (rows), g [M] (columns) and the final
    absolute epsilon (scalar) at which they were computed."""

    f: jnp.ndarray
    g: jnp.ndarray
    eps: jnp.ndarray


def sinkhorn_potentials(x, y, schedule, *, omega: float = 1.5, tiles=None, init=None, scale=None):
    """Log-domain Sinkhorn with epsilon scaling and over-relaxation, for one pair.

    Each sweep at eps_s = schedule[s] * diameter updates
        f <- (1 - omega) f + omega * softmin_eps(C - g)    (rows)
        g <- (1 - omega) g + omega * softmin_eps(C^T - f)  (columns)
    in one `lax.scan`; the last f and g updates are plain, so the column marginals of the
    returned plan are exact and sum P = 1.

    With the dense cost and a concrete schedule, the sweeps run in the absorbed scaling form
    (`_dense_run`): the same iterates, each update a matrix-vector product instead of a
    log-sum-exp over the N x M cost.

    Args:
      x: [N, 3]; y: [M, 3]; schedule: [T] relative epsilons (`eps_schedule`).
      omega: over-relaxation; tiles: None for one dense cost (built once, reused by every
        sweep), else the block shape of the tiled kernels.
      init: optional starting potentials (f [N], g [M]).
      scale: the length the schedule multiplies (default: the pair's diameter).
    Returns:
      `Potentials(f [N], g [M], eps)`, eps the final absolute epsilon.
    """
    chex.assert_rank([x, y], 2)
    unit = diameter(x, y) if scale is None else scale
    eps_all = jnp.asarray(schedule, x.dtype) * unit
    if tiles is None:
        cost = pairwise_dist(x, y)
        rows = lambda g, e: softmin_dense(cost, g, e)
        cols = lambda f, e: softmin_dense(cost.T, f, e)
    else:
        rows = lambda g, e: softmin(x, y, g, e, tiles)
        cols = lambda f, e: softmin(y, x, f, e, tiles)
    f, g = (
        (jnp.zeros(x.shape[0], x.dtype), jnp.zeros(y.shape[0], x.dtype)) if init is None else init
    )
    if tiles is None and isinstance(schedule, np.ndarray):
        for rel, n_relaxed, last in _runs(schedule):
            f, g = _dense_run(cost, f, g, rel * unit, n_relaxed, last, omega, rows, cols)
        return Potentials(f, g, eps_all[-1])

    def sweep(carry, eps):
        f, g = carry
        f = (1 - omega) * f + omega * rows(g, eps)
        g = (1 - omega) * g + omega * cols(f, eps)
        return (f, g), None

    (f, g), _ = lax.scan(sweep, (f, g), eps_all[:-1])
    eps = eps_all[-1]
    f = rows(g, eps)
    return Potentials(f, cols(f, eps), eps)


# Most sweeps one absorbed kernel serves: the scalings' exponents grow with the sweeps (a
# long run at a small epsilon would overflow them), and a fresh kernel costs one exp pass.
ABSORB_EVERY = 8


def _runs(schedule: np.ndarray) -> list[tuple[np.float32, int, bool]]:
    """The sweeps of `sinkhorn_potentials` in runs of one epsilon, each at most
    ABSORB_EVERY sweeps: (relative epsilon, relaxed sweeps, whether the run ends with the
    plain final f and g updates at it)."""
    relaxed = [np.float32(e) for e in schedule[:-1]]
    final = np.float32(schedule[-1])
    runs: list[list] = []
    for e in relaxed:
        if runs and runs[-1][0] == e and runs[-1][1] < ABSORB_EVERY:
            runs[-1][1] += 1
        else:
            runs.append([e, 1, False])
    if runs and runs[-1][0] == final and runs[-1][1] < ABSORB_EVERY:
        runs[-1][2] = True
    else:
        runs.append([final, 0, True])
    return [tuple(r) for r in runs]


def _dense_run(cost, f, g, eps, n_relaxed: int, last: bool, omega: float, rows, cols):
    """`n_relaxed` over-relaxed sweeps at one epsilon (then, with `last`, the plain f and g
    updates) on the dense cost, in the absorbed scaling form.

    With the kernel K_ij = exp((f0_i + g0_j - C_ij) / eps) of the run's starting potentials
    and f = f0 + eps a, g = g0 + eps b, the log-domain updates are exactly
        a <- (1 - omega) a - omega log(K e^b / M),   b <- (1 - omega) b - omega log(K^T e^a / N)
    (omega = 1 for the plain updates), so each sweep costs two matrix-vector products and one
    exp pass builds K for the run. Should K or the scalings leave float32's range (a start
    far from the run's epsilon), the run is redone in the log domain (`rows`, `cols`).

    cost: [N, M]; f: [N]; g: [M]; eps: scalar -> (f [N], g [M]).
    """
    n, m = cost.shape
    kernel = jnp.exp((f[:, None] + g[None, :] - cost) / eps)

    def row(a, b, w):
        return (1 - w) * a - w * jnp.log((kernel @ jnp.exp(b)) / m)

    def col(a, b, w):
        return (1 - w) * b - w * jnp.log((jnp.exp(a) @ kernel) / n)

    def sweep(carry, _):
        a, b = carry
        a = row(a, b, omega)
        return (a, col(a, b, omega)), None

    a, b = jnp.zeros_like(f), jnp.zeros_like(g)
    if n_relaxed:
        (a, b), _ = lax.scan(sweep, (a, b), None, length=n_relaxed)
    if last:
        a = row(a, b, 1.0)
        b = col(a, b, 1.0)
    scaled = (f + eps * a, g + eps * b)

    def log_sweep(carry, _):
        fl, gl = carry
        fl = (1 - omega) * fl + omega * rows(gl, eps)
        return (fl, (1 - omega) * gl + omega * cols(fl, eps)), None

    def log_domain(_):
        fl, gl = lax.scan(log_sweep, (f, g), None, length=n_relaxed)[0] if n_relaxed else (f, g)
        if last:
            fl = rows(gl, eps)
            gl = cols(fl, eps)
        return fl, gl

    finite = jnp.isfinite(scaled[0]).all() & jnp.isfinite(scaled[1]).all()
    return lax.cond(finite, lambda _: scaled, log_domain, None)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def entropic_value(x, y, f, g, eps, tiles):
    """Entropic dual value mean f + mean g of Sinkhorn potentials (the training loss).

    Equals the entropic OT cost when the last update was exact (sum P = 1, as
    `sinkhorn_potentials` returns). Gradients w.r.t. x and y come from the envelope
    theorem (`plan_grad`), not from the iterations; f, g and eps get none (stop them).
    x: [N, 3], y: [N, 3], f, g: [N], eps: scalar -> scalar.
    """
    return jnp.mean(f) + jnp.mean(g)


def _entropic_fwd(x, y, f, g, eps, tiles):
    return entropic_value(x, y, f, g, eps, tiles), (x, y, f, g, eps)


def _entropic_bwd(tiles, res, ct):
    x, y, f, g, eps = res
    gx = plan_grad(x, y, f, g, eps, tiles)
    gy = plan_grad(y, x, g, f, eps, tiles)
    return ct * gx, ct * gy, jnp.zeros_like(f), jnp.zeros_like(g), jnp.zeros_like(eps)


entropic_value.defvjp(_entropic_fwd, _entropic_bwd)


def _centre(x, y):
    """Shifts both clouds of a pair by their joint centroid (distances unchanged)."""
    c = lax.stop_gradient(jnp.concatenate([x, y], axis=0).mean(axis=0))
    return x - c, y - c


def _potentials(x, y, opts: SinkhornOptions, tiles, scale) -> Potentials:
    """Stopped Sinkhorn potentials of one centred pair (`tiles` None: the dense cost)."""
    pot = sinkhorn_potentials(
        lax.stop_gradient(x),
        lax.stop_gradient(y),
        eps_schedule(opts),
        omega=opts.omega,
        tiles=tiles,
        scale=scale,
    )
    return Potentials(*lax.stop_gradient(tuple(pot)))


def _entropic_pair(x, y, opts: SinkhornOptions, tiles, scale):
    """OT_eps(x, y), differentiable in both clouds (x and y may be one array: the gradients of
    both slots add up)."""
    f, g, eps = _potentials(x, y, opts, tiles, scale)
    n = x.shape[0]
    return entropic_value(x, y, f, g, eps, (n, n) if tiles is None else tiles)


def _sinkhorn_pair(x, y, opts: SinkhornOptions, with_bounds: bool):
    """Dense or tiled Sinkhorn on one pair -> (value, lower, upper) scalars."""
    n = x.shape[0]
    x, y = _centre(x, y)
    big = n > opts.tile_threshold
    tiles = (opts.tile_rows, opts.tile_cols) if big else (n, n)
    solve_tiles = tiles if big else None
    # one scale for the pair and, when debiased, its two self-terms
    scale = lax.stop_gradient(diameter(x, y)) if opts.scale is None else opts.scale
    f, g, eps = _potentials(x, y, opts, solve_tiles, scale)
    want_lower = with_bounds or opts.readout == "lower"
    lower = (
        c_transform_bound(lax.stop_gradient(x), lax.stop_gradient(y), g, tiles)
        if want_lower
        else jnp.nan
    )
    if opts.readout == "lower":
        value = lower
    else:
        value = entropic_value(x, y, f, g, eps, tiles)
    if opts.readout == "debiased":
        value = value - 0.5 * sum(_entropic_pair(c, c, opts, solve_tiles, scale) for c in (x, y))
    upper = (
        rounded_plan_bound(lax.stop_gradient(x), lax.stop_gradient(y), f, g, eps, tiles)
        if with_bounds
        else jnp.nan
    )
    return value, lower, upper


@functools.partial(jax.jit, static_argnames=("opts", "with_bounds"))
def sinkhorn_emd(x, y, opts: SinkhornOptions | None = None, with_bounds: bool = False):
    """Batched Sinkhorn EMD, pairs looped with `lax.map` so that each pair's cost stays in
    cache (a vmap over the pairs is slower per pair; docs/benchmarks.md).

    Args:
      x, y: [B, N, 3]; opts: the schedule and readout (None: the eval preset).
      with_bounds: also return bounds.
    Returns:
      value [B], lower [B], upper [B] (nan where not computed).
    """
    opts = PRESETS["eval"] if opts is None else opts
    return lax.map(lambda p: _sinkhorn_pair(p[0], p[1], opts, with_bounds), (x, y))
