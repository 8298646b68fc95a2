"""Evaluation metrics as the field reports them: CD variants at their scales, EMD x10, F-Score.

Every figure names its variant and scale: tables that mix them are what users of these
codebases most often ask about.

    name            what                                      used by
    cd_paper_x1e3   (mean sqrt d1 + mean sqrt d2) x 1e3       DPCG-Net eq. (8)
    cd_l1_x1e3      (mean sqrt d1 + mean sqrt d2) / 2 x 1e3   PCN, PoinTr (PCN split)
    cd_l2_x1e3      (mean d1 + mean d2) x 1e3                 PoinTr, GRNet (PCN split)
    cd_l2_x1e4      (mean d1 + mean d2) x 1e4                 TopNet / Completion3D
    emd_x10         EMD (eq. 7) x 10                          DPCG-Net tables
    fscore          F-Score@0.01 (unscaled, in [0, 1])        PoinTr, GRNet

with d1 the squared nearest distances from the prediction to the ground truth and d2 the
reverse. Averages over a test set are per category first, then the mean of those means
(`per_category_mean`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import chex
import jax.numpy as jnp
import numpy as np

from dpcgjax.losses import emd
from dpcgjax.losses.chamfer import chamfer, masked_mean, nearest_sq_dists, safe_sqrt

# name -> (quantity, chamfer variant or None, scale): the reporting conventions above.
REPORT_SCALES: dict[str, tuple[str, str | None, float]] = {
    "cd_paper_x1e3": ("chamfer", "paper", 1e3),
    "cd_l1_x1e3": ("chamfer", "l1", 1e3),
    "cd_l2_x1e3": ("chamfer", "l2", 1e3),
    "cd_l2_x1e4": ("chamfer", "l2", 1e4),
    "emd_x10": ("emd", None, 10.0),
}


def _scaled_chamfer(name: str) -> Callable:
    _, variant, scale = REPORT_SCALES[name]

    def metric(pred, gt, **kwargs):
        return scale * chamfer(pred, gt, variant, **kwargs)

    metric.__name__ = metric.__qualname__ = name
    metric.__doc__ = f"""Chamfer variant {variant!r} times {scale:g}, as tables report it.

    Args:
      pred: [B, N, 3] predicted points; gt: [B, M, 3] ground truth.
      **kwargs: x_mask, y_mask, backend, passed to `dpcgjax.losses.chamfer`.

    Returns:
      [B] values.
    """
    return metric


cd_paper_x1e3 = _scaled_chamfer("cd_paper_x1e3")
cd_l1_x1e3 = _scaled_chamfer("cd_l1_x1e3")
cd_l2_x1e3 = _scaled_chamfer("cd_l2_x1e3")
cd_l2_x1e4 = _scaled_chamfer("cd_l2_x1e4")


def emd_x10(pred, gt, **kwargs):
    """EMD (paper eq. 7) times 10, the scale of the paper's tables.

    Args:
      pred: [B, N, 3]; gt: [B, N, 3] (equal sizes: EMD is a one-to-one matching).
      **kwargs: passed to `dpcgjax.losses.emd`.

    Returns:
      [B] values.
    """
    return 10.0 * emd(pred, gt, **kwargs)


def fscore(pred, gt, threshold: float = 0.01, *, x_mask=None, y_mask=None, backend: str = "auto"):
    """F-Score@threshold: harmonic mean of precision and recall.

    precision = share of predicted points whose nearest ground-truth point is closer than
    `threshold` (Euclidean, strict <, as PoinTr's open3d-based code); recall = share of
    ground-truth points with a predicted point that close. F = 2 P R / (P + R), 0 when both
    are 0. Not differentiable in any useful sense (a step function).

    Args:
      pred: [B, N, 3] predicted points.
      gt: [B, M, 3] ground-truth points.
      threshold: distance, in the clouds' units (0.01 for PCN's unit-scale objects).
      x_mask, y_mask: optional [B, N] / [B, M] bool, False marks padding.
      backend: nearest-neighbour search, see `dpcgjax.losses.chamfer.nearest_indices`.

    Returns:
      [B] F-scores in [0, 1].

    Raises:
      ValueError: threshold not positive and finite, or bad clouds (see chamfer).
    """
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a positive finite distance, got {threshold!r}")
    d1, d2 = nearest_sq_dists(pred, gt, x_mask=x_mask, y_mask=y_mask, backend=backend)
    precision = masked_mean((safe_sqrt(d1) < threshold).astype(jnp.float32), x_mask)
    recall = masked_mean((safe_sqrt(d2) < threshold).astype(jnp.float32), y_mask)
    denom = precision + recall
    f = jnp.where(denom > 0, 2 * precision * recall / jnp.where(denom > 0, denom, 1.0), 0.0)
    chex.assert_shape(f, (d1.shape[0],))
    return f


def per_category_mean(
    values: Sequence[float], categories: Sequence[str]
) -> tuple[dict[str, float], float]:
    """The field's test-set average: mean per category first, then the mean of those means.

    Args:
      values: [K] per-sample metric values.
      categories: [K] category names (or synset ids), one per value.

    Returns:
      ({category: mean over its samples}, sorted by category; mean of the category means).

    Raises:
      ValueError: empty input, lengths differ, or values not a flat list of finite numbers.
    """
    values = np.asarray(values, dtype=np.float64)
    categories = [str(c) for c in categories]
    if values.ndim != 1:
        raise ValueError(f"values must be a flat [K] list of numbers, got shape {values.shape}")
    if len(values) != len(categories):
        raise ValueError(
            "values and categories must have the same length, "
            f"got {len(values)} and {len(categories)}"
        )
    if len(values) == 0:
        raise ValueError("values is empty; need at least one sample")
    if not np.isfinite(values).all():
        raise ValueError(
            "values contain NaN or inf; a failed sample should be dropped or fixed, not averaged"
        )
    cats = np.asarray(categories)
    per_cat = {c: float(values[cats == c].mean()) for c in sorted(set(categories))}
    return per_cat, float(np.mean(list(per_cat.values())))
