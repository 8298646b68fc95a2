"""The discriminator of DPCG-Net (paper III-B2, Fig. 3): PatchGAN over the GFV.

x and y [B, D] are cut into D/d non-overlapping chunks [1:d], [d+1:2d], ...; chunk i of x and
chunk i of y are concatenated (2d) and judged by one FC network shared by all chunks,
giving one logit per chunk. The paper averages the chunk outputs; the losses (losses/gan.py)
take the per-chunk logits and average the per-chunk BCE.
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from dpcgjax.config import GANConfig
from dpcgjax.models.layers import MLP, check_vectors


def pair_chunks(x: jnp.ndarray, y: jnp.ndarray, d: int) -> jnp.ndarray:
    """x, y [B, D] -> [B, D // d, 2d], row i = concat(x[:, i d:(i+1) d], y[:, i d:(i+1) d])."""
    b, dim = x.shape
    return jnp.concatenate([x.reshape(b, dim // d, d), y.reshape(b, dim // d, d)], axis=-1)


class Discriminator(nn.Module):
    """Shared FC disc_mlp (LeakyReLU 0.2) + 1 on each chunk pair: one logit per chunk.

    Attributes:
      cfg: `cfg.chunk` = d, `cfg.disc_mlp` = hidden sizes.
    """

    cfg: GANConfig

    @nn.compact
    def __call__(self, x: jnp.ndarray, y: jnp.ndarray) -> jnp.ndarray:
        """x (GFV of the partial) [B, D], y (real or generated GFV) [B, D] -> logits [B, D // d]."""
        x = check_vectors(x, None, "Discriminator")
        y = check_vectors(y, x.shape[-1], "Discriminator", "y")
        if y.shape[0] != x.shape[0]:
            raise ValueError(
                f"Discriminator: x and y must have the same batch size, got {x.shape} and {y.shape}"
            )
        d = self.cfg.chunk
        if d <= 0 or x.shape[-1] % d:
            raise ValueError(
                f"Discriminator: the vector size {x.shape[-1]} must be a multiple of the chunk "
                f"size d={d}"
            )
        mlp = MLP((*self.cfg.disc_mlp, 1), activation=lambda h: nn.leaky_relu(h, 0.2), name="mlp")
        logits = mlp(pair_chunks(x, y, d))[..., 0]
        chex.assert_shape(logits, (x.shape[0], x.shape[-1] // d))
        return logits
