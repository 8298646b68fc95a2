"""Earth mover's distance (paper eq. 7) by batched log-domain Sinkhorn, with certified bounds.

    EMD(P1, P2) = min_{phi: P1 -> P2 bijective} 1/|P1| sum_x ||x - phi(x)||_2        (eq. 7)

The cost is the Euclidean distance, not its square. With uniform weights 1/N on both clouds
the optimal transport plan of this cost is a permutation (Birkhoff), so the OT value is eq. 7.

Pieces, each a small pure function:

* Sinkhorn in the log domain, with epsilon scaling (from about the diameter down to a small
  fraction of it, factor 0.5, a few sweeps per level) and over-relaxation, as one `lax.scan`
  over a fixed schedule (fast compile, fixed cost).
* Readouts (REFERENCE.md: the readout matters more than the solver):
    - `c_transform_bound`: f = min_j (C_ij - g_j), g' = min_i (C_ij - f_i),
      LB = mean f + mean g'. A feasible dual for any g, so a certified lower bound.
    - `rounded_plan_bound`: the plan rounded onto the marginals (Altschuler et al. 2017), whose
      cost is a certified upper bound. The LB-UB gap says how tight the figure is.
    - `entropic_value`: the entropic dual mean f + mean g. This is the training loss; its
      gradient comes from the envelope theorem (a custom VJP from the plan), never from
      backprop through the iterations.
* Dense (one N x N cost per pair, pairs looped with `lax.map` so each stays in cache) and
  tiled (an online log-sum-exp over row and column blocks, never N x N) kernels.
* The evaluation metric picks, by size: an exact assignment (scipy's LSA through
  `jax.pure_callback`) up to `exact_max`, and above it a sparse, multiscale solver: a coarse
  Sinkhorn on subsamples predicts where each point goes, a KD-tree keeps the k nearest
  candidates of each point and of its predicted destination, Sinkhorn runs on that sparse
  set, and the result is certified by a dense c-transform lower bound and a real bijection
  (greedy on the plan, leftovers solved exactly) as the upper bound.

Public API: `emd(x, y, *, mode="eval", **options)`, `EMDOptions`, `options_for`, and the
building blocks `sinkhorn_potentials`, `c_transform_bound`, `rounded_plan_bound`,
`entropic_value`, `exact_emd`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from dpcgjax import hostcall

MODES = ("eval", "train")
METHODS = ("auto", "sinkhorn", "sparse", "exact")
READOUTS = ("lower", "entropic")


# ----------------------------------------------------------------------------- options


@dataclass(frozen=True)
class EMDOptions:
    """Knobs of the EMD solver. Epsilons are fractions of the pair's diameter (scale-free).

    Attributes:
      method: "auto" (eval: exact up to `exact_max` points, sparse above; train: sinkhorn),
        "sinkhorn" (dense or tiled JAX Sinkhorn), "sparse" (multiscale kNN Sinkhorn, eval
        only) or "exact" (scipy's LSA on the host, eval only).
      eps_start, eps_end, eps_factor: the Sinkhorn schedule eps_k = max(eps_end,
        eps_start * eps_factor**k), times the diameter.
      sweeps: Sinkhorn sweeps (an f and a g update each) per epsilon level.
      final_sweeps: extra sweeps at eps_end.
      omega: over-relaxation factor (1 = plain Sinkhorn; anything in (0, 2) converges).
      scale: the length the relative epsilons multiply; None: each pair's diameter. Either
        way it is a constant for the gradient (a loss that could lower its entropic bias by
        shrinking the cloud's extent would pull its extreme points inward).
      readout: value of the sinkhorn method: "lower" (the certified c-transform bound) or
        "entropic" (the differentiable entropic dual: the training loss).
      tile_rows, tile_cols: block shape of the tiled kernels (about 8 MB at 256 x 8192).
      tile_threshold: N above which the tiled kernels replace the dense N x N cost.
      exact_max: eval with method "auto": N up to which scipy's exact LSA is used.
      k_near, k_moved: sparse: each point's candidates are its k_near nearest points of the
        other cloud and the k_moved nearest to its predicted destination.
      k_cap: sparse: most candidates kept per point (hubs beyond it lose their costliest).
      coarse, coarse_eps: sparse: subsample size and final epsilon of the coarse solve.
      refine_mid, refine_end, refine_sweeps, refine_final: sparse: the first sparse stage
        anneals coarse_eps -> refine_mid, candidates are rebuilt from its plan, the second
        anneals 2 refine_mid -> refine_end, with refine_sweeps per level (the sparse sweep is
        cheap, so many) and refine_final at the end.
      progress: a tqdm bar over the pairs of the sparse and exact methods (None: when N is
        at least 8192).
    """

    method: str = "auto"
    eps_start: float = 1.0
    eps_end: float = 3e-3
    eps_factor: float = 0.5
    sweeps: int = 10
    final_sweeps: int = 100
    omega: float = 1.5
    scale: float | None = None
    readout: str = "lower"
    tile_rows: int = 256
    tile_cols: int = 8192
    tile_threshold: int = 4096
    exact_max: int = 2048
    k_near: int = 16
    k_moved: int = 32
    k_cap: int = 64
    coarse: int = 1024
    coarse_eps: float = 0.02
    refine_mid: float = 2e-3
    refine_end: float = 1.25e-4
    refine_sweeps: int = 40
    refine_final: int = 200
    progress: bool | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {self.readout!r}")
        for lo, hi in (("eps_end", "eps_start"), ("refine_end", "refine_mid"), ("refine_mid", "coarse_eps")):
            if not 0.0 < getattr(self, lo) <= getattr(self, hi):
                raise ValueError(f"need 0 < {lo} <= {hi}, got {lo}={getattr(self, lo)}, {hi}={getattr(self, hi)}")
        if not 0.0 < self.eps_factor < 1.0:
            raise ValueError(f"eps_factor must lie in (0, 1), got {self.eps_factor}")
        if self.scale is not None and not self.scale > 0:
            raise ValueError(f"scale must be > 0 (a length) or None (the diameter), got {self.scale}")
        if not 0.0 < self.omega < 2.0:
            raise ValueError(f"omega must lie in (0, 2) for Sinkhorn to converge, got {self.omega}")
        positive = ("sweeps", "final_sweeps", "tile_rows", "tile_cols", "tile_threshold", "k_near", "coarse")
        positive += ("refine_sweeps", "refine_final", "k_cap")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.exact_max < 0 or self.k_moved < 0:
            raise ValueError(f"exact_max and k_moved must be >= 0, got {self.exact_max}, {self.k_moved}")


# The metric: accurate. The loss: a short schedule that stops near the point spacing of a
# 1024-point cloud, cheap enough for batch 32 every training step.
EVAL = EMDOptions()
TRAIN = EMDOptions(method="sinkhorn", eps_start=0.25, eps_end=0.01, sweeps=2, final_sweeps=6, readout="entropic")
PRESETS = {"eval": EVAL, "train": TRAIN}


def options_for(mode: str = "eval", **overrides) -> EMDOptions:
    """The preset of `mode` ("eval" or "train") with field overrides, e.g. `eps_end=1e-3`."""
    if mode not in PRESETS:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    fields = {f.name for f in dataclasses.fields(EMDOptions)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown EMD option(s) {unknown}; valid options are {sorted(fields)}")
    return dataclasses.replace(PRESETS[mode], **overrides)


def eps_schedule(opts: EMDOptions) -> np.ndarray:
    """Relative epsilons, one per sweep: `sweeps` per level of the geometric decay, then
    `final_sweeps` at eps_end. -> [T] float32 (times the diameter at run time)."""
    return _schedule(opts.eps_start, opts.eps_end, opts.eps_factor, opts.sweeps, opts.final_sweeps)


def _schedule(start: float, end: float, factor: float, sweeps: int, final: int) -> np.ndarray:
    levels = max(0, math.ceil(math.log(end / start) / math.log(factor)))
    decay = [max(end, start * factor**k) for k in range(levels)]
    return np.asarray(np.repeat(decay, sweeps).tolist() + [end] * final, np.float32)


# ----------------------------------------------------------------------------- geometry


def pairwise_dist(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Euclidean distances a: [M, 3], b: [K, 3] -> [M, K], from coordinate differences (exact;
    used where a cost is built once and reused, as in the dense Sinkhorn)."""
    d = a[:, None, :] - b[None, :, :]
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def _dist_block(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Distances of a block by |a|^2 + |b|^2 - 2ab: a [T, 3], b [Tc, 3] -> [T, Tc].

    A matmul, 3-6x faster than differences here; the caller centres the clouds, which keeps
    the float32 error below ~1e-6 at distances above 1e-2 (5e-4 at worst, near 0).
    """
    d2 = jnp.sum(a * a, axis=1)[:, None] + jnp.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)
    return jnp.sqrt(jnp.maximum(d2, 0.0))


def diameter(x: jnp.ndarray, y: jnp.ndarray) -> jnp.ndarray:
    """Bounding-box diagonal of both clouds x, y: [N, 3] -> scalar (the scale of epsilon)."""
    both = jnp.concatenate([x, y], axis=0)
    span = both.max(axis=0) - both.min(axis=0)
    return jnp.maximum(jnp.sqrt(jnp.sum(span * span)), 1e-12)


def _blocks(a: jnp.ndarray, size: int, value) -> jnp.ndarray:
    """[M, ...] -> [ceil(M / size), size, ...], padding axis 0 with `value`."""
    pad = (-a.shape[0]) % size
    if pad:
        a = jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1), constant_values=value)
    return a.reshape((a.shape[0] // size, size) + a.shape[1:])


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
    col_blocks = (_blocks(b, tc, 0.0), tree(lambda c: _blocks(c, tc, 0), cols), _blocks(jnp.ones(k, bool), tc, False))

    def row_block(args):
        a_blk, r_blk = args

        def body(carry, xs):
            b_c, c_c, v_c = xs
            return step(carry, _dist_block(a_blk, b_c), a_blk, b_c, r_blk, c_c, v_c), None

        return lax.scan(body, init(a_blk.shape[0]), col_blocks)[0]

    out = lax.map(row_block, (_blocks(a, tr, 0.0), tree(lambda r: _blocks(r, tr, 0), rows)))
    return tree(lambda o: o.reshape((-1,) + o.shape[2:])[:m], out)


# ----------------------------------------------------------------------------- kernels
#
# Every Sinkhorn quantity is a reduction over one axis of a function of C_ij. A kernel takes
# the rows cloud a: [M, 3], the columns cloud b: [K, 3] and potentials and reduces over the
# columns; the transposed reduction is the same call with the clouds swapped.


def _lse_rows(z: jnp.ndarray) -> jnp.ndarray:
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
    return -eps * _lse_rows((pot_b[None, :] - cost) / eps) + eps * math.log(cost.shape[1])


def softmin(a, b, pot_b, eps, tiles) -> jnp.ndarray:
    """`softmin_dense` on C = dist(a, b) by an online log-sum-exp over column blocks (a
    running max and a rescaled running sum). a [M, 3], b [K, 3], pot_b [K] -> [M]."""

    def step(carry, cost, a_blk, b_blk, r, p, valid):
        run_max, run_sum = carry
        z = jnp.where(valid[None, :], (p[None, :] - cost) / eps, -jnp.inf)
        new_max = jnp.maximum(run_max, z.max(axis=1))
        run_sum = run_sum * jnp.exp(run_max - new_max) + jnp.sum(jnp.exp(z - new_max[:, None]), axis=1)
        return new_max, run_sum

    init = lambda t: (jnp.full((t,), -jnp.inf, a.dtype), jnp.zeros((t,), a.dtype))
    run_max, run_sum = blockwise(a, b, (), pot_b, step, init, tiles)
    return -eps * (run_max + jnp.log(run_sum)) + eps * math.log(b.shape[0])


def hardmin(a, b, pot_b, tiles) -> jnp.ndarray:
    """The c-transform min_j (C_ij - pot_b_j) on C = dist(a, b): [M, 3], [K, 3], [K] -> [M]."""

    def step(run_min, cost, a_blk, b_blk, r, p, valid):
        return jnp.minimum(run_min, jnp.where(valid[None, :], cost - p[None, :], jnp.inf).min(axis=1))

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


def _plan_cost(a, b, pot_a, pot_b, eps, tiles) -> jnp.ndarray:
    """sum_ij P_ij C_ij for the plan of (pot_a, pot_b) -> scalar."""
    scale = 1.0 / (a.shape[0] * b.shape[0])

    def step(acc, cost, a_blk, b_blk, f, g, valid):
        w = jnp.where(valid[None, :], jnp.exp((f[:, None] + g[None, :] - cost) / eps) * scale, 0.0)
        return acc + jnp.sum(w * cost, axis=1)

    return blockwise(a, b, pot_a, pot_b, step, lambda t: jnp.zeros((t,), a.dtype), tiles).sum()


def _bilinear_cost(a, b, u, v, tiles) -> jnp.ndarray:
    """u^T C v for C = dist(a, b), u: [M], v: [K] -> scalar."""

    def step(acc, cost, a_blk, b_blk, r, c, valid):
        return acc + jnp.sum(jnp.where(valid[None, :], cost * c[None, :], 0.0), axis=1)

    return jnp.dot(u, blockwise(a, b, (), v, step, lambda t: jnp.zeros((t,), a.dtype), tiles))


# ----------------------------------------------------------------------------- Sinkhorn


def sinkhorn_potentials(x, y, schedule, *, omega: float = 1.5, tiles=None, init=None, scale=None):
    """Log-domain Sinkhorn with epsilon scaling and over-relaxation, for one pair.

    Each sweep at eps_s = schedule[s] * diameter updates
        f <- (1 - omega) f + omega * softmin_eps(C - g)    (rows)
        g <- (1 - omega) g + omega * softmin_eps(C^T - f)  (columns)
    in one `lax.scan`; the last f and g updates are plain, so the column marginals of the
    returned plan are exact and sum P = 1.

    Args:
      x: [N, 3]; y: [M, 3]; schedule: [T] relative epsilons (`eps_schedule`).
      omega: over-relaxation; tiles: None for one dense cost (built once, reused by every
        sweep), else the block shape of the tiled kernels.
      init: optional starting potentials (f [N], g [M]).
      scale: the length the schedule multiplies (default: the pair's diameter).
    Returns:
      f: [N], g: [M], eps: the final absolute epsilon.
    """
    chex.assert_rank([x, y], 2)
    eps_all = jnp.asarray(schedule, x.dtype) * (diameter(x, y) if scale is None else scale)
    if tiles is None:
        cost = pairwise_dist(x, y)
        rows = lambda g, e: softmin_dense(cost, g, e)
        cols = lambda f, e: softmin_dense(cost.T, f, e)
    else:
        rows = lambda g, e: softmin(x, y, g, e, tiles)
        cols = lambda f, e: softmin(y, x, f, e, tiles)
    f, g = (jnp.zeros(x.shape[0], x.dtype), jnp.zeros(y.shape[0], x.dtype)) if init is None else init

    def sweep(carry, eps):
        f, g = carry
        f = (1 - omega) * f + omega * rows(g, eps)
        g = (1 - omega) * g + omega * cols(f, eps)
        return (f, g), None

    (f, g), _ = lax.scan(sweep, (f, g), eps_all[:-1])
    eps = eps_all[-1]
    f = rows(g, eps)
    return f, cols(f, eps), eps


# ----------------------------------------------------------------------------- readouts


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


def rounded_plan_bound(x, y, f, g, eps, tiles, *, row_lse=None, col_lse=None, plan_cost=None) -> jnp.ndarray:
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
    plan_cost = plan_cost or (lambda f_, g_, e: _plan_cost(x, y, f_, g_, e, tiles))
    # Row sums of the plan are exp((f - softmin(g)) / eps) / N.
    f1 = f + jnp.minimum(0.0, row_lse(g, eps) - f)
    g_star = col_lse(f1, eps)
    g1 = g + jnp.minimum(0.0, g_star - g)
    err_r = (1.0 - jnp.exp((f1 - row_lse(g1, eps)) / eps)) / n
    err_c = (1.0 - jnp.exp((g1 - g_star) / eps)) / n
    err_r, err_c = jnp.maximum(err_r, 0.0), jnp.maximum(err_c, 0.0)
    spread = _bilinear_cost(x, y, err_r, err_c, tiles) / jnp.maximum(err_r.sum(), 1e-30)
    return plan_cost(f1, g1, eps) + spread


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


# ----------------------------------------------------------------------------- exact


def _lsa_host(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Exact eq. 7 per pair with scipy's LSA in float64: x, y [B, N, 3] -> [B] float32."""
    out = np.empty(x.shape[0], np.float32)
    for b in range(x.shape[0]):
        cost = cdist(np.asarray(x[b], np.float64), np.asarray(y[b], np.float64))
        if not np.isfinite(cost).all():  # traced NaN/inf input: NaN out, as the Sinkhorn path gives
            out[b] = np.nan
            continue
        rows, cols = linear_sum_assignment(cost)
        out[b] = cost[rows, cols].mean()
    return out


def exact_emd(x, y) -> jnp.ndarray:
    """Exact EMD by scipy's `linear_sum_assignment` through `jax.pure_callback` (works under
    jit; no gradient). O(N^3) on the host: ~0.1 s at 1024, ~0.7 s at 2048, minutes at 16384.
    x, y: [B, N, 3] -> [B]."""
    out = jax.ShapeDtypeStruct((x.shape[0],), jnp.float32)
    return hostcall.pure_callback(_lsa_host, out, lax.stop_gradient(x), lax.stop_gradient(y), vmap_method="sequential")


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
        z = (pot_b[None, :] - _dist_block(a_blk, b)) / eps
        pot = -eps * _lse_rows(z) + eps * math.log(b.shape[0])
        return pot, jax.nn.softmax(z, axis=1) @ b

    pot, dest = lax.map(block, _blocks(a, tiles[0], 0.0))
    return pot.reshape(-1)[: a.shape[0]], dest.reshape(-1, 3)[: a.shape[0]]


@functools.partial(jax.jit, static_argnames=("opts",))
def coarse_guide(x, y, sub, opts: EMDOptions):
    """Coarse dense Sinkhorn on subsamples, extended to every point of one pair.

    Args:
      x, y: [N, 3]; sub: [m] int32 indices of the subsample (the same for both clouds).
    Returns:
      f0 [N], g0 [N]: the coarse potentials' c-transforms at the coarse epsilon, a warm start;
      tx [N, 3]: the predicted destination of each x_i in y (barycentric projection of the
      coarse plan); ty [N, 3]: that of each y_j in x.
    """
    xs, ys = x[sub], y[sub]
    sched = _schedule(opts.eps_start, opts.coarse_eps, opts.eps_factor, opts.sweeps, opts.sweeps)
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
    pairs = [(own, tree_y.query(x, kn, workers=-1)[1]), (own, tree_y.query(tx, km, workers=-1)[1]) if km else None]
    pairs += [(tree_x.query(y, kn, workers=-1)[1], own), (tree_x.query(ty, km, workers=-1)[1], own) if km else None]
    rows, cols = [], []
    for p in filter(None, pairs):
        r, c = np.broadcast_arrays(p[0].reshape(n, -1), p[1].reshape(n, -1))
        rows.append(r.reshape(-1))
        cols.append(c.reshape(-1))
    key = np.sort(np.concatenate(rows).astype(np.int64) * n + np.concatenate(cols))
    key = key[np.r_[True, key[1:] != key[:-1]]]  # unique; np.unique's hashing was 10x slower
    r, c = key // n, key % n
    cost = np.linalg.norm(x[r] - y[c], axis=1)
    if cap:
        # Hubs (a point that is many others' candidate) set the padded width: drop their
        # costliest edges, from both views so they describe one set, but keep every row's and
        # column's cheapest edge.
        order = np.argsort(cost, kind="stable")
        r, c, cost = r[order], c[order], cost[order]
        rank_r, rank_c = _rank_within(r, n), _rank_within(c, n)
        keep = ((rank_r < cap) & (rank_c < cap)) | (rank_r == 0) | (rank_c == 0)
        r, c, cost = r[keep], c[keep], cost[keep]
    width = 8 * -(-max(np.bincount(r, minlength=n).max(), np.bincount(c, minlength=n).max()) // 8)
    return _padded_view(r, c, cost, n, width) + _padded_view(c, r, cost, n, width)


def _rank_within(group: np.ndarray, n: int) -> np.ndarray:
    """Position of each element among those of its group, in the current order."""
    order = np.argsort(group, kind="stable")
    sorted_group = group[order]
    rank = np.empty(len(group), np.int64)
    rank[order] = np.arange(len(group)) - np.searchsorted(sorted_group, sorted_group)
    return rank


def _padded_view(owner: np.ndarray, other: np.ndarray, cost: np.ndarray, n: int, width: int):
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
    return -eps * _lse_rows((pot_b[idx] - cost) / eps) + eps * math.log(pot_b.shape[0])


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


def sparse_emd_pair(x, y, opts: EMDOptions, with_upper: bool = False):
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
    stage1 = _schedule(opts.coarse_eps, opts.refine_mid, opts.eps_factor, opts.refine_sweeps, opts.refine_sweeps)
    stage2 = _schedule(2 * opts.refine_mid, opts.refine_end, opts.eps_factor, opts.refine_sweeps, opts.refine_final)
    for sched in (stage1, stage2):
        sets = tuple(jnp.asarray(a) for a in candidate_sets(x, y, tx, ty, opts.k_near, opts.k_moved, opts.k_cap))
        f, g, eps, tx, ty = _refine_stage(x, y, sets, f, g, jnp.asarray(sched), opts.omega)
    tiles = (opts.tile_rows, opts.tile_cols)
    lower, upper = _sparse_readout(x, y, sets, f, g, eps, tiles, with_upper)
    return float(lower), float(upper)


# ----------------------------------------------------------------------------- public API


def _is_concrete(a) -> bool:
    return not isinstance(a, jax.core.Tracer)


def validate_pair(x, y) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Checks two batches of clouds at the boundary; returns them as float arrays.

    Raises:
      ValueError: rank other than 3, last dim not 3, unequal B or N, empty clouds, or NaN/inf
        in concrete (non-traced) inputs.
    """
    out = []
    for name, a in (("x", x), ("y", y)):
        if not isinstance(a, (jax.Array, np.ndarray)):
            a = np.asarray(a)
        if a.ndim != 3:
            raise ValueError(f"emd: {name} must have shape [B, N, 3] (rank 3), got shape {tuple(a.shape)}")
        if a.shape[-1] != 3:
            raise ValueError(f"emd: {name} must have 3 coordinates in its last dim, got shape {tuple(a.shape)}")
        if a.shape[0] == 0 or a.shape[1] == 0:
            raise ValueError(f"emd: {name} is empty (shape {tuple(a.shape)}); need B >= 1 clouds of N >= 1 points")
        if not jnp.issubdtype(a.dtype, jnp.floating):
            a = a.astype(np.float32)
        if _is_concrete(a) and not bool(np.isfinite(np.asarray(a)).all()):
            raise ValueError(f"emd: {name} contains NaN or inf coordinates; clean the clouds first")
        out.append(a)
    x, y = out
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"emd: x and y need the same batch size, got {x.shape[0]} and {y.shape[0]}")
    if x.shape[1] != y.shape[1]:
        raise ValueError(
            f"emd: eq. 7 matches equal-size clouds one-to-one, got N={x.shape[1]} (x) and N={y.shape[1]} (y); "
            "subsample the larger cloud first"
        )
    return jnp.asarray(x), jnp.asarray(y)


def _centre(x, y):
    """Shifts both clouds of a pair by their joint centroid (distances unchanged)."""
    c = lax.stop_gradient(jnp.concatenate([x, y], axis=0).mean(axis=0))
    return x - c, y - c


def _sinkhorn_pair(x, y, opts: EMDOptions, with_bounds: bool):
    """Dense or tiled Sinkhorn on one pair -> (value, lower, upper) scalars."""
    n = x.shape[0]
    x, y = _centre(x, y)
    big = n > opts.tile_threshold
    tiles = (opts.tile_rows, opts.tile_cols) if big else (n, n)
    f, g, eps = sinkhorn_potentials(
        lax.stop_gradient(x),
        lax.stop_gradient(y),
        eps_schedule(opts),
        omega=opts.omega,
        tiles=tiles if big else None,
        scale=opts.scale,
    )
    f, g, eps = lax.stop_gradient((f, g, eps))
    want_lower = with_bounds or opts.readout == "lower"
    lower = c_transform_bound(lax.stop_gradient(x), lax.stop_gradient(y), g, tiles) if want_lower else jnp.nan
    if opts.readout == "lower":
        value = lower
    else:
        value = entropic_value(x, y, f, g, eps, tiles)
    upper = rounded_plan_bound(lax.stop_gradient(x), lax.stop_gradient(y), f, g, eps, tiles) if with_bounds else jnp.nan
    return value, lower, upper


@functools.partial(jax.jit, static_argnames=("opts", "with_bounds"))
def sinkhorn_emd(x, y, opts: EMDOptions = EVAL, with_bounds: bool = False):
    """Batched Sinkhorn EMD, pairs looped with `lax.map` (each pair's cost stays in cache;
    a vmap over 8 pairs at 2048 was 2.7x slower per pair here).

    Args:
      x, y: [B, N, 3]; opts: the schedule and readout; with_bounds: also return bounds.
    Returns:
      value [B], lower [B], upper [B] (nan where not computed).
    """
    return lax.map(lambda p: _sinkhorn_pair(p[0], p[1], opts, with_bounds), (x, y))


def _resolve(mode: str, options: dict) -> EMDOptions:
    opts = options_for(mode, **options)
    if mode == "train" and opts.method in ("sparse", "exact"):
        raise ValueError(f"mode='train' needs a gradient: method must be 'sinkhorn' or 'auto', got {opts.method!r}")
    return opts


def _show_progress(opts: EMDOptions, n: int) -> bool:
    return opts.progress if opts.progress is not None else n >= 8192


def emd(x, y, *, mode: str = "eval", return_bounds: bool = False, **options):
    """Earth mover's distance of eq. 7 for a batch of equal-size clouds.

        EMD(P1, P2) = min_phi 1/|P1| sum_x ||x - phi(x)||_2, phi a bijection  (eq. 7)

    Args:
      x, y: [B, N, 3] numpy or jax arrays, the same B and N.
      mode: "eval" (the metric: accurate, no gradient) or "train" (the loss: a short
        Sinkhorn schedule with an envelope-theorem gradient; `emd(x, y, mode="train")`).
      return_bounds: also return a certified lower and upper bound per pair.
      **options: any `EMDOptions` field, overriding the mode's preset (e.g. method="sinkhorn",
        eps_end=1e-3, sweeps=20, tile_threshold=1024).
    Returns:
      [B] EMD values, or (value, lower, upper), each [B], with return_bounds. Eval: the
      exact value up to `exact_max` points, the certified c-transform lower bound above it.
      Train: the entropic dual (biased high by the entropy at eps_end; ranks like EMD).

    Raises:
      ValueError: bad shapes, empty clouds, NaN/inf, unknown options, or the host-side
        sparse method called on traced (jitted) inputs.
    """
    if mode not in MODES:
        raise ValueError(f"emd: mode must be one of {MODES}, got {mode!r}")
    x, y = validate_pair(x, y)
    opts = _resolve(mode, options)
    n = x.shape[1]
    traced = not (_is_concrete(x) and _is_concrete(y))
    method = opts.method
    if method == "auto":
        method = "sinkhorn" if mode == "train" else ("exact" if n <= opts.exact_max else "sparse")
        if method == "sparse" and traced:
            method = "sinkhorn"  # the sparse solver runs on the host between jitted stages
    if method == "sparse" and traced:
        raise ValueError(
            "emd: method='sparse' builds its candidate sets on the host and needs concrete arrays; "
            "call emd outside jit, or use method='sinkhorn' or 'exact' inside jit"
        )
    if method == "exact":
        value = exact_emd(x, y)
        out = (value, value, value)
    elif method == "sparse":
        # Always bracket the sparse value: its lower bound is certified but can be loose where
        # the candidate sets miss the optimal matching (seen on completions at 16384 points:
        # [0.0064, 0.0559] for a car whose 2048-point exact EMD is 0.050), so a wide bracket
        # must not pass silently.
        out = _sparse_batch(x, y, opts, True)
        _warn_if_loose(np.asarray(out[1]), np.asarray(out[2]))
    else:
        out = sinkhorn_emd(x, y, opts, return_bounds)
    if method in ("exact", "sparse") or opts.readout == "lower":
        out = tuple(_no_gradient(v, x, y) for v in out)
    return out if return_bounds else out[0]


@jax.custom_vjp
def _no_gradient(value, x, y):
    """`value`, with a backward pass that raises: the eval readouts are computed from
    stop-gradient inputs, and silent zeros would be the worst answer to jax.grad."""
    return value


def _no_gradient_fwd(value, x, y):
    return value, None


def _no_gradient_bwd(_, ct):
    raise ValueError(
        "emd: mode='eval' (the exact, sparse or lower-bound readout) has no gradient; "
        "differentiate emd(x, y, mode='train') instead"
    )


_no_gradient.defvjp(_no_gradient_fwd, _no_gradient_bwd)


GAP_WARN = 0.05  # relative (upper - lower) / upper above which the sparse value is flagged


def _warn_if_loose(lower: np.ndarray, upper: np.ndarray) -> None:
    gap = (upper - lower) / np.maximum(upper, 1e-12)
    if np.any(gap > GAP_WARN):
        import warnings

        worst = int(np.argmax(gap))
        warnings.warn(
            f"emd: the sparse solver's bracket is loose for {int((gap > GAP_WARN).sum())} of {len(gap)} pairs "
            f"(worst: pair {worst}, lower {lower[worst]:.4g}, upper {upper[worst]:.4g}); the value returned is the "
            "lower bound. Use return_bounds=True, or EMD on random subsets of <= 2048 points (exact).",
            RuntimeWarning,
            stacklevel=3,
        )


def _sparse_batch(x, y, opts: EMDOptions, with_upper: bool):
    """Sparse solver over the pairs of a batch, with a progress bar on long work."""
    from tqdm.auto import tqdm

    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    lower, upper = [], []
    for b in tqdm(range(x.shape[0]), desc="emd", disable=not _show_progress(opts, x.shape[1]), leave=False):
        c = np.concatenate([x[b], y[b]]).mean(axis=0)
        lo, up = sparse_emd_pair(x[b] - c, y[b] - c, opts, with_upper)
        lower.append(lo)
        upper.append(up)
    lower = jnp.asarray(lower, jnp.float32)
    return lower, lower, jnp.asarray(upper, jnp.float32)
