"""The PointNet classifier of the paper's classification test (section IV-E, Table VII).

Shared MLP [64, 128, 256, 1024] (ReLU), max-pool, FC [512, 256] (ReLU, dropout when
training) + FC n_classes.
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from dpcgjax.models.layers import MLP, check_points, masked_max_pool


class PointNetClassifier(nn.Module):
    """PointNet without transform nets.

    Attributes:
      n_classes: number of classes (8 ShapeNet categories).
      point_mlp: shared per-point MLP sizes.
      head_mlp: FC hidden sizes after the max-pool.
      dropout_rate: dropout after each hidden head layer, only when `train=True` (then
        `apply` needs a "dropout" rng); 0 turns it off.
    """

    n_classes: int = 8
    point_mlp: tuple[int, ...] = (64, 128, 256, 1024)
    head_mlp: tuple[int, ...] = (512, 256)
    dropout_rate: float = 0.3

    @nn.compact
    def __call__(
        self, points: jnp.ndarray, mask: jnp.ndarray | None = None, *, train: bool = False
    ) -> jnp.ndarray:
        """points [B, N, 3], mask [B, N] bool or None -> logits [B, n_classes]."""
        points, mask = check_points(points, mask, "PointNetClassifier")
        h = masked_max_pool(MLP(self.point_mlp, activate_last=True, name="points")(points), mask)
        for i, width in enumerate(self.head_mlp):
            h = nn.relu(nn.Dense(width, name=f"head_{i}")(h))
            h = nn.Dropout(self.dropout_rate, deterministic=not train)(h)
        logits = nn.Dense(self.n_classes, name="logits")(h)
        chex.assert_shape(logits, (points.shape[0], self.n_classes))
        return logits
