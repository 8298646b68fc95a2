"""The N-DPC encoder (paper section III-A): PointNet with self-attention -> GFV.

points [B, N, 3] -> shared MLP enc_mlp1 -> f [B, N, 256] -> max-pool g [B, 256]
-> F = concat(f, tile(g)) [B, N, 512] -> self-attention F' [B, N, 512]
-> shared MLP enc_mlp2 -> max-pool -> GFV G [B, 1024].

Clouds of different sizes share a batch by padding with a mask: padded points are left out
of both max-pools and are never attended to, so a padded cloud gets the GFV of the unpadded one.

Memory: the attention matrix is N x N per cloud (2048 points: 4M float32 entries, 16 MiB per
cloud; 400 MiB for a batch of 24, about twice that when the backward pass keeps the softmax).
"""

from __future__ import annotations

from collections.abc import Callable

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from dpcgjax.config import ModelConfig
from dpcgjax.models.layers import (
    MLP,
    ConcatDense,
    batched_matmul,
    check_points,
    dot_general_for,
    masked_max_pool,
)


def concat_shared(feats: jnp.ndarray, shared: jnp.ndarray) -> jnp.ndarray:
    """concat(feats, tile(shared)): feats [B, N, C], shared [B, S] -> [B, N, C + S]."""
    tiled = jnp.broadcast_to(shared[:, None, :], feats.shape[:2] + shared.shape[-1:])
    return jnp.concatenate([feats, tiled], axis=-1)


class SelfAttention(nn.Module):
    """SAGAN-style self-attention over the points of each cloud.

    q = W_q F, k = W_k F (C/8 channels), v = W_v F (C channels);
    A = softmax_keys(q k^T / sqrt(C/8)); F' = gamma * A v + F, gamma a scalar initialised to 0,
    so the block starts as the identity. The 1/sqrt(C/8) scale is the Transformer's, not
    SAGAN's: without it the logits of 512-channel features are large enough to saturate the
    softmax at initialisation.

    Attributes:
      dot_general: the projections' and attention's matmul, as in `MLP`; the softmax stays
        float32 either way.
    """

    dot_general: Callable = jax.lax.dot_general

    @nn.compact
    def __call__(
        self, feats: jnp.ndarray, mask: jnp.ndarray | None = None, shared: jnp.ndarray | None = None
    ) -> jnp.ndarray:
        """feats [B, N, C], mask [B, N] bool or None -> [B, N, C].

        With `shared` [B, S], the block attends over F = concat(feats, tile(shared)) without
        building it first: its rows of W_v give a value term that is the same for every point,
        and a softmax row sums to 1, so A (F W_v) = (A feats) W_v,feats + shared W_v,shared,
        which multiplies A by C channels, not C + S. The output is then [B, N, C + S].
        """
        terms = (feats,) if shared is None else (feats, shared[:, None, :])
        c = sum(t.shape[-1] for t in terms)
        c_qk = max(c // 8, 1)
        dot = self.dot_general
        q = ConcatDense(c_qk, dot_general=dot, name="query")(*terms)
        k = ConcatDense(c_qk, dot_general=dot, name="key")(*terms)
        logits = batched_matmul(q, k, dot, transpose_b=True) / jnp.sqrt(float(c_qk))
        if mask is not None:
            # Padded keys get a finite minimum: exp() of it underflows to exactly 0, and a cloud
            # with no real point gets a uniform row instead of NaN.
            logits = jnp.where(mask[:, None, :], logits, jnp.finfo(logits.dtype).min)
        attn = nn.softmax(logits, axis=-1)
        attended = (batched_matmul(attn, feats, dot, transpose_b=False),) + terms[1:]
        gamma = self.param("gamma", nn.initializers.zeros_init(), ())
        full = feats if shared is None else concat_shared(feats, shared)
        return gamma * ConcatDense(c, dot_general=dot, name="value")(*attended) + full


class Encoder(nn.Module):
    """PointNet encoder with self-attention (paper III-A), giving the GFV.

    enc_mlp1 has a ReLU after each layer. enc_mlp2 has a ReLU on its hidden layers and none
    after the last (PCN's convention), so the GFV is a max of linear features: real-valued,
    possibly negative. The generator's output is linear to match.

    Attributes:
      cfg: sizes; `cfg.attention=False` drops the attention block (PCN's encoder).
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, points: jnp.ndarray, mask: jnp.ndarray | None = None) -> jnp.ndarray:
        """Encodes a batch of clouds.

        Args:
          points: [B, N, 3].
          mask: [B, N] bool, False for padding, or None. Every cloud needs one real point.
        Returns:
          GFV [B, cfg.gfv_dim].
        """
        points, mask = check_points(points, mask, "Encoder")
        b, n, _ = points.shape
        dot = dot_general_for(self.cfg.matmul_dtype)
        f = MLP(self.cfg.enc_mlp1, activate_last=True, dot_general=dot, name="mlp1")(points)
        g = masked_max_pool(f, mask)
        if self.cfg.attention:
            feats = SelfAttention(dot, name="attention")(f, mask, shared=g)
        else:
            feats = concat_shared(f, g)
        h = MLP(self.cfg.enc_mlp2, dot_general=dot, name="mlp2")(feats)
        gfv = masked_max_pool(h, mask)
        chex.assert_shape(gfv, (b, self.cfg.gfv_dim))
        return gfv
