"""Training augmentation: one random similarity-like transform per view, applied alike to the
partial and the complete cloud, then a sparser, jittered partial.

Pure numpy and a pure function of the Generator it is given, so a resumed run draws the same
augmentations as an uninterrupted one.
"""

from __future__ import annotations

import numpy as np

from dpcgjax.config import AugmentConfig
from dpcgjax.data.partials import mask_partial

BOX = 0.5  # PCN-normalised clouds lie in [-0.5, 0.5]^3


def view_transform(cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """A [3, 3] linear map: per-axis scale, then a rotation about +y, then an optional x mirror."""
    scale = rng.uniform(cfg.scale[0], cfg.scale[1], size=3)
    theta = np.deg2rad(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    flip = np.diag([-1.0 if cfg.mirror and rng.random() < 0.5 else 1.0, 1.0, 1.0])
    return flip @ rot @ np.diag(scale)


def sparser(partial: np.ndarray, keep: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """[N, 3] -> [N, 3]: a random fraction of the points, resampled back to N with repeats."""
    n = len(partial)
    k = max(1, int(round(n * rng.uniform(keep[0], keep[1]))))
    kept = rng.choice(n, k, replace=False)
    return partial[np.concatenate([kept, rng.choice(kept, n - k)])]


def masked_view(
    complete: np.ndarray, n: int, ratio: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """[G, 3] -> [n, 3]: the complete cloud without the fraction r ~ U(ratio) of its points
    nearest a random one of them, resampled to n points (with repeats when fewer remain)."""
    kept = mask_partial(complete, rng.uniform(ratio[0], ratio[1]), rng)
    return kept[rng.choice(len(kept), n, replace=len(kept) < n)]


def augment_view(
    partial: np.ndarray, complete: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One view's (partial [N, 3], complete [G, 3]) -> augmented copies of the same shapes.

    The complete cloud is kept inside the unit box: if the transform pushes it out, both clouds
    shrink by the same factor, about the origin (the clouds are centred).
    """
    m = view_transform(cfg, rng)
    complete = complete @ m.T
    partial = sparser(partial, cfg.keep, rng) @ m.T
    # Drawn only when on, so that runs without masking see the same augmentations as before.
    if cfg.mask_prob > 0 and rng.random() < cfg.mask_prob:
        partial = masked_view(complete, len(partial), cfg.mask_ratio, rng)
    extent = np.abs(complete).max()
    if extent > BOX:
        complete, partial = complete * (BOX / extent), partial * (BOX / extent)
    partial = partial + rng.normal(scale=cfg.jitter, size=partial.shape)
    return partial.astype(np.float32), complete.astype(np.float32)


def augment_batch(batch: dict, cfg: AugmentConfig, rng: np.random.Generator) -> dict:
    """{"partial": [B, N, 3], "complete": [B, G, 3], ...} -> the same with each view augmented."""
    if not cfg.enabled:
        return batch
    pairs = [augment_view(p, c, cfg, rng) for p, c in zip(batch["partial"], batch["complete"])]
    return dict(
        batch, partial=np.stack([p for p, _ in pairs]), complete=np.stack([c for _, c in pairs])
    )
