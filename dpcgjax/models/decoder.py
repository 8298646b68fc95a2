"""The N-DPC decoder (paper section III-A): GFV -> coarse points -> dense points.

Coarse: FC coarse_mlp (ReLU) + FC M*3 gives C [B, M, 3].
Dense: local features L [B, M, 256] from a PointNet++-style grouping of the k nearest coarse
points around each coarse point; then, for each of the g^2 grid offsets of each coarse point,
the shared MLP fold_mlp + 3 on concat(grid, L, C, G), plus C as a residual, gives the
M * g^2 dense points (point m * g^2 + j is grid offset j of coarse point m, as in PCN).

The first dense layer is factorised: W . concat(grid, L, C, G) = W_grid grid + W_L L + W_C C
+ W_G G, with W_G G once per cloud, W_L L + W_C C once per coarse point and only W_grid grid
per dense point, so the [B, M g^2, 2 + 256 + 3 + 1024] concatenation is never built.
"""

from __future__ import annotations

from collections.abc import Callable

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from dpcgjax.config import ModelConfig
from dpcgjax.models.layers import MLP, ConcatDense, check_vectors, dot_general_for


def grid_2d(rows: int, cols: int, scale: float) -> jnp.ndarray:
    """A rows x cols grid in [-scale, scale]^2, row-major: [rows * cols, 2]."""
    u, v = jnp.meshgrid(
        jnp.linspace(-scale, scale, rows), jnp.linspace(-scale, scale, cols), indexing="ij"
    )
    return jnp.stack([u.ravel(), v.ravel()], axis=-1)


def knn_indices(points: jnp.ndarray, k: int) -> jnp.ndarray:
    """Indices of each point's k nearest points in its own cloud (itself first), brute force.

    Args:
      points: [B, M, 3].
      k: neighbours, at most M.
    Returns:
      [B, M, k] int32, with no gradient (the choice of neighbours is not differentiable).
    """
    p = jax.lax.stop_gradient(points)
    sq = jnp.sum(p * p, axis=-1)
    # The expanded form keeps [B, M, M] (not [B, M, M, 3]); its rounding only matters for ties.
    d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * jnp.einsum("bmc,bnc->bmn", p, p)
    _, idx = jax.lax.top_k(-d2, k)
    return jax.lax.stop_gradient(idx)


def group_relative(points: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """Neighbour minus centre coordinates. points [B, M, 3], idx [B, M, k] -> [B, M, k, 3]."""
    neighbours = jax.vmap(lambda p, i: p[i])(points, idx)
    return neighbours - points[:, :, None, :]


class CoarseHead(nn.Module):
    """FC coarse_mlp (ReLU) + FC M*3: GFV [B, D] -> coarse [B, M, 3]."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, gfv: jnp.ndarray) -> jnp.ndarray:
        dot = dot_general_for(self.cfg.matmul_dtype)
        flat = MLP((*self.cfg.coarse_mlp, self.cfg.n_coarse * 3), dot_general=dot, name="mlp")(gfv)
        return flat.reshape(gfv.shape[0], self.cfg.n_coarse, 3)


class LocalFeatures(nn.Module):
    """PointNet++ set abstraction on the coarse cloud: C [B, M, 3] -> L [B, M, local_mlp[-1]].

    Each coarse point's k nearest coarse points, relative to it, go through the shared MLP
    local_mlp (ReLU after every layer) and are max-pooled.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, coarse: jnp.ndarray) -> jnp.ndarray:
        rel = group_relative(coarse, knn_indices(coarse, self.cfg.local_k))
        dot = dot_general_for(self.cfg.matmul_dtype)
        return MLP(self.cfg.local_mlp, activate_last=True, dot_general=dot, name="mlp")(rel).max(
            axis=2
        )


class FoldMLP(nn.Module):
    """Shared MLP hidden + 3 on concat(terms), its first layer factorised (see ConcatDense).

    Attributes:
      hidden: hidden sizes (ReLU after each); the output has 3 channels, linear.
      dot_general: the layers' matmul, as in `MLP`.
    """

    hidden: tuple[int, ...]
    dot_general: Callable = jax.lax.dot_general

    @nn.compact
    def __call__(self, *terms: jnp.ndarray) -> jnp.ndarray:
        """terms: arrays [..., C_i] that broadcast together -> [broadcast shape, 3]."""
        dot = self.dot_general
        h = nn.relu(ConcatDense(self.hidden[0], dot_general=dot, name="first")(*terms))
        return MLP((*self.hidden[1:], 3), dot_general=dot, name="rest")(h)


class Decoder(nn.Module):
    """N-DPC decoder (paper III-A); with `local_features=False` it is PCN's decoder.

    Attributes:
      cfg: sizes (coarse_mlp, n_coarse, local_mlp, local_k, grid_size, grid_scale, fold_mlp).
      local_features: include L in the folding input (N-DPC); False drops it (PCN).
    """

    cfg: ModelConfig
    local_features: bool = True

    @nn.compact
    def __call__(
        self, gfv: jnp.ndarray, grid_idx: jnp.ndarray | None = None
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Decodes GFVs.

        Args:
          gfv: [B, cfg.gfv_dim].
          grid_idx: [k] int, fold only these of the g^2 grid offsets (a training shortcut:
            the fold is continuous in the grid coordinates); None folds all of them.
        Returns:
          (coarse [B, M, 3], dense [B, M * k, 3]), k = g^2 unless grid_idx is given.
        """
        cfg = self.cfg
        gfv = check_vectors(gfv, cfg.gfv_dim, "Decoder", "gfv")
        if self.local_features and not 1 <= cfg.local_k <= cfg.n_coarse:
            raise ValueError(
                f"Decoder: local_k must be in [1, n_coarse={cfg.n_coarse}], got {cfg.local_k}"
            )
        grid = grid_2d(cfg.grid_size, cfg.grid_size, cfg.grid_scale)
        if grid_idx is not None:
            grid = grid[grid_idx]
        b, m, gg = gfv.shape[0], cfg.n_coarse, grid.shape[0]
        coarse = CoarseHead(cfg, name="coarse")(gfv)
        # Folding input terms, shaped to broadcast to [B, M, k, .]: the order is the
        # concatenation's, concat(grid, L, C, G).
        terms = [grid[None, None]]
        if self.local_features:
            terms.append(LocalFeatures(cfg, name="local")(coarse)[:, :, None])
        terms += [coarse[:, :, None], gfv[:, None, None]]
        fold = FoldMLP(tuple(cfg.fold_mlp), dot_general_for(cfg.matmul_dtype), name="fold")
        offsets = fold(*terms)
        dense = (coarse[:, :, None] + offsets).reshape(b, m * gg, 3)
        chex.assert_shape([coarse, dense], [(b, m, 3), (b, m * gg, 3)])
        return coarse, dense
