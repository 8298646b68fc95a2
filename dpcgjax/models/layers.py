"""Building blocks the networks share: shared MLPs, a dense layer over a concatenation that is
never built, masked max-pooling and the checks every public module runs on its inputs."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpcgjax.config import MATMUL_DTYPES

# Contractions shorter than this stay in float32: they cost little, and their inputs are
# coordinates, which bfloat16's 8-bit mantissa would round to ~0.002 of the unit box.
MIN_LOW_PRECISION_CONTRACTION = 16


def _bf16(x: jnp.ndarray) -> jnp.ndarray:
    return x.astype(jnp.bfloat16)


def _dot32(a: jnp.ndarray, b: jnp.ndarray, dims) -> jnp.ndarray:
    return jax.lax.dot_general(a, b, dims, preferred_element_type=jnp.float32)


def _bf16_matmul(dims, da_dims, db_dims, *, db_cotangent_first: bool) -> Callable:
    """A bfloat16-input matmul `dot_general(a, b, dims)` with a VJP of its own: da = g . b over
    `da_dims` on bfloat16 inputs, and db over `db_dims` (as g . a with `db_cotangent_first`,
    else a . g) in float32. db contracts the long row axis of both operands, a layout that
    XLA's CPU runs slower in bfloat16 than in float32 ([32768, 256] x [32768, 256]: 59 against
    38 ms), while da's layout runs 1.5x faster in bfloat16. Both gradients are float32:
    autodiff through the casts would round the weight gradient to bfloat16."""

    @jax.custom_vjp
    def mm(a, b):
        return _dot32(_bf16(a), _bf16(b), dims)

    def fwd(a, b):
        bb = _bf16(b)
        return _dot32(_bf16(a), bb, dims), (a, bb)

    def bwd(res, g):
        a, bb = res
        db = _dot32(g, a, db_dims) if db_cotangent_first else _dot32(a, g, db_dims)
        return _dot32(_bf16(g), bb, da_dims), db

    mm.defvjp(fwd, bwd)
    return mm


_MM = (((1,), (0,)), ((), ()))  # [R, C] @ [C, D]
_BMM = (((2,), (1,)), ((0,), (0,)))  # [B, N, C] @ [B, C, M]
_BMM_T = (((2,), (2,)), ((0,), (0,)))  # [B, N, C] @ [B, M, C]^T
# da: [R, D] x [C, D] -> [R, C]; dw: [R, C] x [R, D] -> [C, D].
_mm_bf16 = _bf16_matmul(
    _MM, (((1,), (1,)), ((), ())), (((0,), (0,)), ((), ())), db_cotangent_first=False
)
# da: [B, N, M] x [B, C, M] -> [B, N, C]; db: [B, N, C] x [B, N, M] -> [B, C, M].
_bmm_bf16 = _bf16_matmul(_BMM, _BMM_T, (((1,), (1,)), ((0,), (0,))), db_cotangent_first=False)
# da: [B, N, M] x [B, M, C] -> [B, N, C]; db: [B, N, M] x [B, N, C] -> [B, M, C].
_bmm_t_bf16 = _bf16_matmul(_BMM_T, _BMM, (((1,), (1,)), ((0,), (0,))), db_cotangent_first=True)

_BF16_KERNELS = {(2, _MM): _mm_bf16, (3, _BMM): _bmm_bf16, (3, _BMM_T): _bmm_t_bf16}


def bfloat16_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """`lax.dot_general` on bfloat16 inputs with float32 accumulation and a float32 result.

    Only the matmul's inputs are rounded: parameters, activations and everything outside the
    matmul stay float32 (the CPU runs bfloat16 matmuls 1.7-1.9x faster, other bfloat16 ops
    slower). The model's three matmul shapes (a 2-D matmul, a batched one and a batched one
    against a transpose) carry a VJP of their own (`_bf16_matmul`): the input-side gradient
    on bfloat16 inputs, the weight-side one in float32, both returned in float32. Any other
    shape differentiates through the casts.
    """
    del preferred_element_type
    (contract, _), _ = dimension_numbers
    if math.prod(lhs.shape[d] for d in contract) < MIN_LOW_PRECISION_CONTRACTION:
        return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision)
    dims = tuple(tuple(tuple(d) for d in pair) for pair in dimension_numbers)
    kernel = _BF16_KERNELS.get((lhs.ndim, dims)) if lhs.ndim == rhs.ndim else None
    if kernel is not None:
        return kernel(lhs, rhs)
    return _dot32(_bf16(lhs), _bf16(rhs), dimension_numbers)


# CPU flags of native bfloat16 matmuls (x86: AVX-512 BF16, AMX; Arm: BF16). Without one, XLA
# emulates bfloat16 and its matmuls run slower than float32's (0.6x on an AVX2-only EPYC).
_NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")


def cpu_has_native_bfloat16(cpuinfo: str | None = None) -> bool | None:
    """Whether this CPU runs bfloat16 matmuls natively (None: unknown, no /proc/cpuinfo)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return None
    words = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            words.update(value.split())
    return any(flag in words for flag in _NATIVE_BF16_FLAGS) if words else None


def dot_general_for(matmul_dtype: str) -> Callable:
    """The dot_general of a config's `matmul_dtype`: lax's own for float32."""
    if matmul_dtype not in MATMUL_DTYPES:
        raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES}, got {matmul_dtype!r}")
    return bfloat16_dot_general if matmul_dtype == "bfloat16" else jax.lax.dot_general


def matmul(x: jnp.ndarray, w: jnp.ndarray, dot_general: Callable = jax.lax.dot_general):
    """x [..., C] @ w [C, C'] through `dot_general`."""
    return dot_general(x, w, (((x.ndim - 1,), (0,)), ((), ())))


def batched_matmul(a: jnp.ndarray, b: jnp.ndarray, dot_general: Callable, *, transpose_b: bool):
    """a [B, N, C] @ b [B, C, M] (or b^T for b [B, M, C] with transpose_b) -> [B, N, M]."""
    contract_b = 2 if transpose_b else 1
    return dot_general(a, b, (((2,), (contract_b,)), ((0,), (0,))))


class MLP(nn.Module):
    """A shared MLP (PointNet's 1x1 convolutions): Dense layers on the last axis.

    Rows are flattened to one [rows, C] matrix first, so that each layer is a single large
    matmul for XLA, whatever the leading shape.

    Attributes:
      features: output size of each layer.
      activation: applied after every layer but the last.
      activate_last: also apply `activation` after the last layer.
      dot_general: the layers' matmul (`dot_general_for(cfg.matmul_dtype)`).
    """

    features: Sequence[int]
    activation: Callable = nn.relu
    activate_last: bool = False
    dot_general: Callable = jax.lax.dot_general

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """x [..., C] -> [..., features[-1]]."""
        lead = x.shape[:-1]
        h = x.reshape(-1, x.shape[-1])
        for i, width in enumerate(self.features):
            h = nn.Dense(width, dot_general=self.dot_general, name=f"dense_{i}")(h)
            if i < len(self.features) - 1 or self.activate_last:
                h = self.activation(h)
        return h.reshape(*lead, h.shape[-1])


class ConcatDense(nn.Module):
    """W . concat(x_1, ..., x_k) + b, computed as sum_i W_i . x_i without building the concat.

    Each x_i keeps its own leading shape and the terms are summed with broadcasting, so a term
    that is the same for many rows (a cloud's GFV, a coarse point's features) is multiplied
    once and broadcast. The kernel is stored whole, [sum_i C_i, features], rows in the order of
    the inputs, so it is exactly the kernel of a Dense layer on the concatenation.

    Attributes:
      features: output size.
      dot_general: the matmul, as in `MLP`.
    """

    features: int
    dot_general: Callable = jax.lax.dot_general

    @nn.compact
    def __call__(self, *xs: jnp.ndarray) -> jnp.ndarray:
        """xs: arrays [..., C_i] whose leading shapes broadcast -> [broadcast shape, features]."""
        widths = [x.shape[-1] for x in xs]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(widths), self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        out = bias
        start = 0
        for x, width in zip(xs, widths):
            out = out + _last_axis_matmul(x, kernel[start : start + width], self.dot_general)
            start += width
        return out


def _last_axis_matmul(x: jnp.ndarray, w: jnp.ndarray, dot_general: Callable) -> jnp.ndarray:
    """x [..., C] @ w [C, C'] as one [rows, C] matmul."""
    return matmul(x.reshape(-1, x.shape[-1]), w, dot_general).reshape(*x.shape[:-1], w.shape[-1])


def masked_max_pool(x: jnp.ndarray, mask: jnp.ndarray | None) -> jnp.ndarray:
    """Max over points, padding excluded.

    Args:
      x: [B, N, C] per-point features.
      mask: [B, N] bool, False for padding, or None (every point is real).
    Returns:
      [B, C]. A cloud with no real point pools to zeros rather than -inf.
    """
    if mask is None:
        return x.max(axis=1)
    pooled = jnp.where(mask[:, :, None], x, -jnp.inf).max(axis=1)
    return jnp.where(mask.any(axis=1, keepdims=True), pooled, 0.0)


def check_points(points, mask, where: str) -> tuple[jnp.ndarray, jnp.ndarray | None]:
    """Validates a batch of clouds at a public boundary.

    Args:
      points: [B, N, 3] array-like.
      mask: [B, N] (bool, or 0/1) or None.
      where: the caller's name, for the message.
    Returns:
      (points as a float array, mask as bool or None).
    Raises:
      ValueError: when a shape is not the one expected.
    """
    points = jnp.asarray(points)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"{where}: points must have shape [B, N, 3], got {points.shape}")
    if points.shape[1] == 0:
        raise ValueError(
            f"{where}: points must hold at least one point per cloud, got {points.shape}"
        )
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.float32)
    if mask is None:
        return points, None
    mask = jnp.asarray(mask)
    if mask.shape != points.shape[:2]:
        raise ValueError(
            f"{where}: mask must have shape [B, N] = {points.shape[:2]}, got {mask.shape}"
        )
    return points, mask.astype(bool)


def check_vectors(x, dim: int | None, where: str, name: str = "x") -> jnp.ndarray:
    """Validates a batch of vectors [B, dim] (any width when dim is None)."""
    x = jnp.asarray(x)
    if x.ndim != 2 or (dim is not None and x.shape[-1] != dim):
        expected = "[B, D]" if dim is None else f"[B, {dim}]"
        raise ValueError(f"{where}: {name} must have shape {expected}, got {x.shape}")
    return x
