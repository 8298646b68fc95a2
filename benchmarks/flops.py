"""FLOP counts of the encoder-decoder and the matmul peak that MFU is measured against: the
hand count of the network's matmuls, XLA's count of a compiled computation, and the best
`jnp.dot` of two square matrices."""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

from dpcgjax import config as C


def timed(fn: Callable[[], object]) -> float:
    """Seconds of one call of `fn`."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def xla_flops(compiled) -> float:
    """The "flops" of a compiled computation's cost analysis (a dict, or a list of dicts)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, dict):
        cost = [cost]
    return float(sum(c.get("flops", 0.0) for c in cost or []))


def _mlp_flops(rows: int, widths) -> int:
    """2 * rows * sum(in * out) of a shared MLP with layer sizes widths = (in, h1, ..., out)."""
    return 2 * rows * sum(a * b for a, b in zip(widths[:-1], widths[1:]))


def forward_matmul_flops(
    cfg: C.ModelConfig, batch: int, n_input: int, grid_points: int | None = None
) -> int:
    """Matmul FLOPs of one AutoEncoder forward as dpcgjax computes it (ndpc decoder).

    Encoder: mlp1, self-attention (q, k projections of f per point and of g per cloud, q k^T,
    A f, then (A f) W_v,f per point and g W_v,g per cloud), mlp2. Decoder: the
    coarse FC head, the kNN distance einsum, the local MLP on M * k neighbours, the folding
    MLP with its first layer factorised (W_L L and W_C C per coarse point, W_G G per cloud,
    W_grid grid once), then the rest per dense point. Elementwise work is not counted.
    `grid_points` folds that many of the g^2 grid offsets (`EDConfig.train_grid`).
    """
    n, m, k = n_input, cfg.n_coarse, cfg.local_k
    gg = cfg.grid_size**2 if grid_points is None else grid_points
    c = 2 * cfg.enc_mlp1[-1]
    enc = _mlp_flops(n, (3, *cfg.enc_mlp1)) + _mlp_flops(n, (c, *cfg.enc_mlp2))
    if cfg.attention:
        c_qk, half = max(c // 8, 1), cfg.enc_mlp1[-1]  # F = concat(f, tile(g)): half each
        enc += 2 * n * half * (2 * c_qk + c) + 2 * half * (2 * c_qk + c)
        enc += 2 * n * n * (c_qk + half)
    h0 = cfg.fold_mlp[0]
    dec = _mlp_flops(1, (cfg.gfv_dim, *cfg.coarse_mlp, 3 * m))
    dec += 2 * m * m * 3 + _mlp_flops(m * k, (3, *cfg.local_mlp))
    dec += 2 * m * (cfg.local_mlp[-1] + 3) * h0 + 2 * cfg.gfv_dim * h0
    dec += _mlp_flops(m * gg, (*cfg.fold_mlp, 3))
    return batch * (enc + dec) + 2 * gg * 2 * h0


def matmul_peak(n: int = 2048, reps: int = 8, dtype=jnp.float32) -> float:
    """Best FLOP/s of a jitted [n, n] @ [n, n] of `dtype` (float32) over `reps` timings,
    accumulated and returned in float32 (as the model's bfloat16 matmuls are)."""
    a = jax.random.normal(jax.random.key(0), (n, n), dtype)
    b = jax.random.normal(jax.random.key(1), (n, n), dtype)
    dot = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
    dot(a, b).block_until_ready()
    best = min(timed(lambda: dot(a, b).block_until_ready()) for _ in range(reps))
    return 2.0 * n**3 / best


class Peak:
    """The float32 matmul peak, re-measured on demand; the best sample so far is the peak."""

    def __init__(self, quick: bool = False):
        self.samples: list[float] = []
        self.quick = quick

    def measure(self) -> float:
        best = matmul_peak(2048, reps=4 if self.quick else 8)
        self.samples.append(best if self.quick else max(best, matmul_peak(4096, reps=3)))
        return self.value

    @property
    def value(self) -> float:
        return max(self.samples)
