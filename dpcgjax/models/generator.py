"""The generator of DPCG-Net (paper III-B1, Fig. 2): GFV x -> regenerated GFV G(x), no noise.

V1 = FC 512 (x); V2 = FC 256 (V1); V3 = FC 256 (V2);
M1 = concat(V2, V3) (512); V4 = FC 512 (M1); M2 = concat(V1, V4) (1024); G(x) = FC D (M2).
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from dpcgjax.config import GANConfig
from dpcgjax.models.layers import check_vectors


class Generator(nn.Module):
    """FC generator with U-Net-like skip connections (Fig. 2).

    Hidden layers use LeakyReLU(0.2). The output layer is linear: the encoder's GFV is a
    max-pool of linear features (see Encoder), so it is real-valued and can be negative, and
    a bounded or non-negative output activation could not reach it.

    With `cfg.residual`, G(x) = x + F(x), F this network with its output layer zero at the
    start.

    Attributes:
      cfg: `cfg.gen_dims` = (V1, V2, V3, V4) sizes; `cfg.residual`.
      out_dim: size of G(x), the GFV size D.
    """

    cfg: GANConfig
    out_dim: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """x [B, D_in] -> G(x) [B, out_dim]."""
        x = check_vectors(x, None, "Generator")
        if len(self.cfg.gen_dims) != 4:
            raise ValueError(
                "Generator: gen_dims must hold the 4 sizes (V1, V2, V3, V4), got "
                f"{self.cfg.gen_dims}"
            )
        d1, d2, d3, d4 = self.cfg.gen_dims
        act = lambda h: nn.leaky_relu(h, 0.2)
        v1 = act(nn.Dense(d1, name="fc1")(x))
        v2 = act(nn.Dense(d2, name="fc2")(v1))
        v3 = act(nn.Dense(d3, name="fc3")(v2))
        v4 = act(nn.Dense(d4, name="fc4")(jnp.concatenate([v2, v3], axis=-1)))
        m2 = jnp.concatenate([v1, v4], axis=-1)
        if not self.cfg.residual:
            out = nn.Dense(self.out_dim, name="out")(m2)
        elif x.shape[-1] != self.out_dim:
            raise ValueError(
                f"Generator: a residual G needs out_dim == input size, got {self.out_dim} and "
                f"{x.shape[-1]}"
            )
        else:  # G(x) = x + F(x), F zero at the start: G begins as the identity
            zeros = nn.initializers.zeros
            out = x + nn.Dense(self.out_dim, kernel_init=zeros, bias_init=zeros, name="out")(m2)
        chex.assert_shape(out, (x.shape[0], self.out_dim))
        return out
