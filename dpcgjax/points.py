"""Fixed-size point clouds, numpy only: PCN's resampling and mask padding.

Every reader, loader and batcher that needs a cloud of exactly ``n`` points comes here, so this
module imports nothing of the package (the readers in `dpcgjax.io` and the batcher in
`dpcgjax.data.pipeline` both depend on it, never the other way round).
"""

from __future__ import annotations

import numpy as np


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """PCN's ``resample_pcd``: a random permutation, then random duplicates if K < n.

    Args:
      points: ``[K, 3]``, K >= 1.
      n: output size.
      rng: the numpy Generator to draw from.

    Returns:
      ``[n, 3]`` (same dtype): n distinct input points if K >= n, else all K points (in random
      order) followed by n - K random repeats.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"resample expects points of shape [K, 3], got {list(points.shape)}")
    if len(points) == 0:
        raise ValueError("resample got zero points; a partial cloud needs at least one")
    if int(n) != n or n <= 0:
        raise ValueError(f"resample needs a positive size n, got {n!r}")
    k = len(points)
    idx = rng.permutation(k)
    if k < n:
        idx = np.concatenate([idx, rng.integers(k, size=n - k)])
    return points[idx[:n]]


def pad_with_mask(points: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Pads ``[K, 3]`` to ``[n, 3]`` and marks which rows are real.

    Padding repeats the first point rather than writing zeros, so a max-pool that ignores the
    mask still only sees coordinates of the cloud.

    Returns:
      ``(points [n, 3], mask [n] bool)``; ``mask[:K]`` is True.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(
            f"pad_with_mask expects points of shape [K, 3] with K >= 1, got {list(points.shape)}"
        )
    k = len(points)
    if k > n:
        raise ValueError(f"pad_with_mask: cloud has {k} points, more than n={n}; resample it first")
    padded = np.concatenate([points, np.repeat(points[:1], n - k, axis=0)])
    mask = np.arange(n) < k
    return padded, mask
