"""Fixed-size point clouds, numpy only: PCN's resampling, mask padding and the merge of a scan's
observed points into its completion.

Every reader, loader and batcher that needs a cloud of exactly ``n`` points comes here, so this
module imports nothing of the package (the readers in `dpcgjax.io` and the batcher in
`dpcgjax.data.pipeline` both depend on it, never the other way round).
"""

from __future__ import annotations

import numpy as np

KNN = 16  # keep_observed: nearest completion points each scan point may replace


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


def keep_observed(
    dense: np.ndarray, observed: np.ndarray, rng: np.random.Generator, max_share: float = 0.5
) -> np.ndarray:
    """A completion with the scan's own points in it: each scan point takes the place of its
    nearest completion point, so the size and the density stay those of ``dense``.

    The network regenerates the visible part too, and less exactly than the scan measured it;
    keeping the measured points is the usual input-preservation step of completion methods.
    Replacing the nearest points (not random ones) keeps the observed region from holding
    both clouds at double density. Not part of the paper's DPCG-Net, so it is opt-in
    (``Completer.complete(keep_input=True)``).

    Args:
      dense: ``[n, 3]`` the completion.
      observed: ``[K, 3]`` the partial scan, in the same frame. Duplicate rows count once.
      rng: draws the scan points kept past the cap, and the order in which scan points claim
        their nearest completion point (a claimed point goes to the next scan point's
        second nearest, and so on; past ``KNN`` neighbours a random free one).
      max_share: at most this share of the output is scan points (a random subset of the scan
        past it), so a dense scan cannot crowd out the completed part.

    Returns:
      ``[n, 3]`` (dense's dtype): ``min(K', max_share n)`` scan points (K' distinct), then the
      completion points not replaced, in their original order.
    """
    from scipy.spatial import cKDTree

    dense, observed = np.asarray(dense), np.unique(np.asarray(observed), axis=0)
    if dense.ndim != 2 or dense.shape[1] != 3 or observed.ndim != 2 or observed.shape[1] != 3:
        raise ValueError(
            f"keep_observed expects [n, 3] and [K, 3] clouds, got {list(dense.shape)} and "
            f"{list(observed.shape)}"
        )
    if not 0.0 <= max_share <= 1.0:
        raise ValueError(f"keep_observed: max_share must lie in [0, 1], got {max_share!r}")
    n = len(dense)
    k = min(len(observed), int(max_share * n))
    kept = observed[rng.permutation(len(observed))[:k]]
    taken = np.zeros(n, bool)
    if k:
        _, near = cKDTree(dense).query(kept, k=min(KNN, n))
        near = near.reshape(k, -1)
        owner = np.full(k, -1)
        for col in near.T:  # each round, a free scan point claims its next nearest
            free = np.flatnonzero(owner < 0)
            cand = col[free]
            cand_free = ~taken[cand]
            first = np.unique(cand[cand_free], return_index=True)[1]
            winners = free[np.flatnonzero(cand_free)[first]]
            owner[winners] = col[winners]
            taken[col[winners]] = True
        left = np.flatnonzero(owner < 0)
        taken[rng.choice(np.flatnonzero(~taken), len(left), replace=False)] = True
    return np.concatenate([kept.astype(dense.dtype), dense[~taken]])
