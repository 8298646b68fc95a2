"""The baseline decoders of the paper's tables (FC, Folding, PCN, TopNet), with N-DPC's
`(coarse, dense)` interface, and `make_decoder` that picks one by `cfg.decoder`.

Baselines that have no coarse stage of their own (fc, folding, topnet) report as `coarse` a
fixed strided subset of their dense output: every g^2-th point, M points in all.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import flax.linen as nn
import jax.numpy as jnp

from dpcgjax.config import DECODERS, ModelConfig
from dpcgjax.models.decoder import Decoder, FoldMLP, grid_2d
from dpcgjax.models.layers import MLP, ConcatDense, check_vectors, dot_general_for


def strided_coarse(dense: jnp.ndarray, n_coarse: int) -> jnp.ndarray:
    """Every (n_dense // n_coarse)-th point: dense [B, n_dense, 3] -> [B, n_coarse, 3]."""
    stride = dense.shape[1] // n_coarse
    return dense[:, ::stride][:, :n_coarse]


def grid_shape(n: int) -> tuple[int, int]:
    """The most nearly square rows x cols with rows * cols = n (16384 -> 128 x 128)."""
    rows = max(r for r in range(1, math.isqrt(n) + 1) if n % r == 0)
    return rows, n // rows


def tree_degrees(n: int, n_levels: int) -> tuple[int, ...]:
    """Children per node of each tree level, their product n, the largest first.

    The prime factors of n are dealt to the level with the smallest product so far
    (16384 over 6 levels -> (8, 8, 4, 4, 4, 4)). A prime n gives (n, 1, ..., 1).
    """
    factors, rest, p = [], n, 2
    while p * p <= rest:
        while rest % p == 0:
            factors.append(p)
            rest //= p
        p += 1
    if rest > 1:
        factors.append(rest)
    levels = [1] * n_levels
    for f in sorted(factors, reverse=True):
        levels[levels.index(min(levels))] *= f
    return tuple(sorted(levels, reverse=True))


class FCDecoder(nn.Module):
    """PCN's "fc" baseline: FC coarse_mlp (ReLU) + FC n_dense*3, straight to the dense cloud."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, gfv: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """gfv [B, D] -> (coarse [B, M, 3], dense [B, n_dense, 3])."""
        cfg = self.cfg
        gfv = check_vectors(gfv, cfg.gfv_dim, "FCDecoder", "gfv")
        dot = dot_general_for(cfg.matmul_dtype)
        dense = MLP((*cfg.coarse_mlp, cfg.n_dense * 3), dot_general=dot, name="mlp")(gfv).reshape(
            gfv.shape[0], cfg.n_dense, 3
        )
        return strided_coarse(dense, cfg.n_coarse), dense


class FoldingDecoder(nn.Module):
    """FoldingNet-style decoder: two folds of one 2-D grid of n_dense points.

    fold 1: MLP fold_mlp + 3 on concat(grid, G); fold 2: the same on concat(fold 1, G).
    The G term of each fold's first layer is computed once per cloud.

    Attributes:
      cfg: sizes.
      grid_scale: the grid spans [-grid_scale, grid_scale]^2 (a choice; the first layer
        learns whatever scale it needs).
    """

    cfg: ModelConfig
    grid_scale: float = 0.5

    @nn.compact
    def __call__(self, gfv: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """gfv [B, D] -> (coarse [B, M, 3], dense [B, n_dense, 3])."""
        cfg = self.cfg
        gfv = check_vectors(gfv, cfg.gfv_dim, "FoldingDecoder", "gfv")
        grid = grid_2d(*grid_shape(cfg.n_dense), self.grid_scale)[None]
        g = gfv[:, None]
        dot = dot_general_for(cfg.matmul_dtype)
        folded = FoldMLP(tuple(cfg.fold_mlp), dot, name="fold1")(grid, g)
        dense = FoldMLP(tuple(cfg.fold_mlp), dot, name="fold2")(folded, g)
        chex.assert_shape(dense, (gfv.shape[0], cfg.n_dense, 3))
        return strided_coarse(dense, cfg.n_coarse), dense


class TopNetDecoder(nn.Module):
    """TopNet-style hierarchical tree decoder, n_dense leaves.

    The root MLP maps G to degrees[0] nodes of node_dim features; at each next level a shared
    MLP on concat(node feature, G) gives each node degrees[i] children (tanh features), and
    the last level gives 3-D points (linear). The paper retrains TopNet with "L=8" and 16384
    outputs; what L names is not stated, so node_dim and n_levels are attributes.

    Attributes:
      cfg: sizes (gfv_dim, n_dense, n_coarse).
      node_dim: features per tree node.
      n_levels: tree depth (the product of the degrees is n_dense).
      hidden: hidden sizes of every level's MLP (ReLU).
    """

    cfg: ModelConfig
    node_dim: int = 8
    n_levels: int = 6
    hidden: tuple[int, ...] = (256, 64)

    @nn.compact
    def __call__(self, gfv: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """gfv [B, D] -> (coarse [B, M, 3], dense [B, n_dense, 3])."""
        cfg = self.cfg
        gfv = check_vectors(gfv, cfg.gfv_dim, "TopNetDecoder", "gfv")
        b = gfv.shape[0]
        degrees = tree_degrees(cfg.n_dense, self.n_levels)
        dot = dot_general_for(cfg.matmul_dtype)
        root = MLP((*self.hidden, degrees[0] * self.node_dim), dot_general=dot, name="root")
        nodes = nn.tanh(root(gfv))
        nodes = nodes.reshape(b, degrees[0], self.node_dim)
        for level, degree in enumerate(degrees[1:], start=1):
            last = level == len(degrees) - 1
            width = 3 if last else self.node_dim
            h = nn.relu(
                ConcatDense(self.hidden[0], dot_general=dot, name=f"level{level}_first")(
                    nodes, gfv[:, None]
                )
            )
            h = MLP((*self.hidden[1:], degree * width), dot_general=dot, name=f"level{level}_rest")(
                h
            )
            nodes = (h if last else nn.tanh(h)).reshape(b, nodes.shape[1] * degree, width)
        chex.assert_shape(nodes, (b, cfg.n_dense, 3))
        return strided_coarse(nodes, cfg.n_coarse), nodes


def make_decoder(cfg: ModelConfig) -> nn.Module:
    """The decoder `cfg.decoder` names: "ndpc", "pcn", "folding", "fc" or "topnet"."""
    if cfg.decoder == "ndpc":
        return Decoder(cfg)
    if cfg.decoder == "pcn":
        return Decoder(cfg, local_features=False)
    if cfg.decoder == "folding":
        return FoldingDecoder(cfg)
    if cfg.decoder == "fc":
        return FCDecoder(cfg)
    if cfg.decoder == "topnet":
        return TopNetDecoder(cfg)
    raise ValueError(f"decoder must be one of {DECODERS}, got {cfg.decoder!r}")


def with_decoder(cfg: ModelConfig, name: str, *, attention: bool | None = None) -> ModelConfig:
    """cfg with decoder `name`, and the encoder attention that goes with it.

    Args:
      cfg: the config to copy.
      name: one of "ndpc", "pcn", "folding", "fc", "topnet".
      attention: None keeps cfg.attention, except for "pcn", whose encoder has none (False).
    Returns:
      A new ModelConfig.
    """
    if name not in DECODERS:
        raise ValueError(f"decoder must be one of {DECODERS}, got {name!r}")
    if attention is None:
        attention = False if name == "pcn" else cfg.attention
    return dataclasses.replace(cfg, decoder=name, attention=attention)
