"""The encoder-decoder of the first training stage (paper III-A, Fig. 1): partial -> GFV -> points.

The GAN stage uses its two halves apart, through `method=AutoEncoder.encode` and
`method=AutoEncoder.decode`, with the same parameters.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpcgjax.config import ModelConfig
from dpcgjax.models.baselines import make_decoder
from dpcgjax.models.encoder import Encoder


class AutoEncoder(nn.Module):
    """Encoder (N-DPC's, or PCN's without attention) and the decoder `cfg.decoder` names.

    Attributes:
      cfg: model sizes.
    """

    cfg: ModelConfig

    def setup(self):
        self.encoder = Encoder(self.cfg)
        self.decoder = make_decoder(self.cfg)

    def encode(self, points: jnp.ndarray, mask: jnp.ndarray | None = None) -> jnp.ndarray:
        """points [B, N, 3], mask [B, N] bool or None -> GFV [B, D]."""
        return self.encoder(points, mask)

    def decode(
        self, gfv: jnp.ndarray, grid_idx: jnp.ndarray | None = None
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """GFV [B, D] -> (coarse [B, M, 3], dense [B, n_dense, 3]); grid_idx (N-DPC and PCN
        only) folds a subset of the grid offsets, as `Decoder` says."""
        if grid_idx is None:
            return self.decoder(gfv)
        return self.decoder(gfv, grid_idx)

    def __call__(
        self,
        points: jnp.ndarray,
        mask: jnp.ndarray | None = None,
        grid_idx: jnp.ndarray | None = None,
    ) -> dict:
        """points [B, N, 3] -> dict(gfv [B, D], coarse [B, M, 3], dense [B, n_dense, 3])."""
        gfv = self.encode(points, mask)
        coarse, dense = self.decode(gfv, grid_idx)
        return {"gfv": gfv, "coarse": coarse, "dense": dense}


def init_autoencoder(cfg: ModelConfig, rng: jax.Array, n_input: int) -> dict:
    """Fresh parameters of AutoEncoder(cfg) for clouds of n_input points (any N works later)."""
    if n_input < 1:
        raise ValueError(f"n_input must be a positive number of points, got {n_input}")
    dummy = jnp.zeros((1, n_input, 3), jnp.float32)
    return jax.jit(AutoEncoder(cfg).init)(rng, dummy)["params"]


def count_params(params) -> int:
    """Number of scalars in a parameter pytree (arrays or ShapeDtypeStructs)."""
    return sum(math.prod(x.shape) for x in jax.tree.leaves(params))
