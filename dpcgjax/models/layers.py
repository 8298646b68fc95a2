"""Building blocks the networks share: shared MLPs, a dense layer over a concatenation that is
never built, masked max-pooling and the checks every public module runs on its inputs."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax.numpy as jnp


class MLP(nn.Module):
    """A shared MLP (PointNet's 1x1 convolutions): Dense layers on the last axis.

    Rows are flattened to one [rows, C] matrix first, so that each layer is a single large
    matmul for XLA, whatever the leading shape.

    Attributes:
      features: output size of each layer.
      activation: applied after every layer but the last.
      activate_last: also apply `activation` after the last layer.
    """

    features: Sequence[int]
    activation: Callable = nn.relu
    activate_last: bool = False

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """x [..., C] -> [..., features[-1]]."""
        lead = x.shape[:-1]
        h = x.reshape(-1, x.shape[-1])
        for i, width in enumerate(self.features):
            h = nn.Dense(width, name=f"dense_{i}")(h)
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
    """

    features: int

    @nn.compact
    def __call__(self, *xs: jnp.ndarray) -> jnp.ndarray:
        """xs: arrays [..., C_i] whose leading shapes broadcast -> [broadcast shape, features]."""
        widths = [x.shape[-1] for x in xs]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(widths), self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        out = bias
        start = 0
        for x, width in zip(xs, widths):
            out = out + _last_axis_matmul(x, kernel[start : start + width])
            start += width
        return out


def _last_axis_matmul(x: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    """x [..., C] @ w [C, C'] as one [rows, C] matmul."""
    return (x.reshape(-1, x.shape[-1]) @ w).reshape(*x.shape[:-1], w.shape[-1])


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
