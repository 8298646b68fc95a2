"""Fixed-shape numpy batches from a `PackedSplit`, for jit steps that must never recompile.

Every batch of every epoch has the same shapes. Shuffling and resampling are pure functions
of (seed, epoch, batch index), so a resumed run sees the batches an uninterrupted one saw,
and the background prefetch thread cannot change what comes out.
"""

from __future__ import annotations

import queue
import threading
from typing import Iterator

import chex
import numpy as np

from dpcgjax.data.pcn import PackedSplit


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
        raise ValueError(f"pad_with_mask expects points of shape [K, 3] with K >= 1, got {list(points.shape)}")
    k = len(points)
    if k > n:
        raise ValueError(f"pad_with_mask: cloud has {k} points, more than n={n}; resample it first")
    padded = np.concatenate([points, np.repeat(points[:1], n - k, axis=0)])
    mask = np.arange(n) < k
    return padded, mask


def steps_per_epoch(packed: PackedSplit, batch_size: int, drop_last: bool = True) -> int:
    """Batches in one epoch over all V views: ``V // B`` (or ``ceil(V / B)`` without drop_last)."""
    if batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    v = len(packed)
    return v // batch_size if drop_last else -(-v // batch_size)


def epoch_order(n_views: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The order of the views in an epoch: ``[V] int64``, a permutation fixed by (seed, epoch)."""
    if not shuffle:
        return np.arange(n_views)
    return np.random.default_rng([seed, epoch, 0]).permutation(n_views)


def make_batch(
    packed: PackedSplit,
    index: np.ndarray,
    n_input: int,
    rng: np.random.Generator,
    n_gt: int | None = None,
) -> dict[str, np.ndarray]:
    """One batch of the views ``index: [B]``.

    Returns:
      ``{"partial": [B, n_input, 3] f32, "complete": [B, G or n_gt, 3] f32, "label": [B] i32,
      "index": [B] i32}``.
    """
    models = packed.partial_model[index]
    partial = np.stack([resample(packed.partial(i), n_input, rng) for i in index]).astype(np.float32)
    if n_gt is None:
        complete = np.asarray(packed.complete[models], dtype=np.float32)
    else:
        g = packed.complete.shape[1]
        complete = np.stack([packed.complete[m][np.sort(rng.choice(g, n_gt, replace=False))]
                             for m in models]).astype(np.float32)
    return {
        "partial": partial,
        "complete": complete,
        "label": packed.labels[models].astype(np.int32),
        "index": np.asarray(index, np.int32),
    }


def batch_iterator(
    packed: PackedSplit,
    batch_size: int,
    n_input: int,
    *,
    seed: int,
    epoch: int,
    shuffle: bool = True,
    drop_last: bool = True,
    n_gt: int | None = None,
    prefetch: int = 2,
    start: int = 0,
) -> Iterator[dict[str, np.ndarray]]:
    """One epoch of fixed-shape batches over every partial view (all 8 per model in train).

    Args:
      packed: the split.
      batch_size: B.
      n_input: partials are resampled to this size (PCN's resample_pcd).
      seed, epoch: fix the shuffle and every random draw of the epoch.
      shuffle: permute the views (else file order).
      drop_last: drop the last incomplete batch. Without it, the last batch is filled up with
        views from the start of the epoch and ``valid`` marks the real entries, so shapes stay
        fixed and every view is seen exactly once among the valid entries.
      n_gt: a random subset of each ground truth of this size (cheaper losses); None: all G.
      prefetch: batches prepared ahead on a background thread (0: none, all in this thread).
      start: the first batch to produce (resuming mid-epoch costs nothing for skipped batches).

    Yields:
      ``{"partial": [B, n_input, 3] f32, "complete": [B, G or n_gt, 3] f32, "label": [B] i32,
      "index": [B] i32 (view index), "valid": [B] bool}``.
    """
    v = len(packed)
    g = packed.complete.shape[1]
    if batch_size <= 0 or n_input <= 0:
        raise ValueError(f"batch_size and n_input must be positive, got {batch_size} and {n_input}")
    if seed < 0 or epoch < 0:
        raise ValueError(f"seed and epoch must be non-negative integers, got {seed} and {epoch}")
    if n_gt is not None and not 0 < n_gt <= g:
        raise ValueError(f"n_gt={n_gt} must lie in [1, {g}] (the ground-truth size)")
    if drop_last and v < batch_size:
        raise ValueError(f"the split has {v} views, fewer than batch_size={batch_size}; lower the "
                         "batch size or pass drop_last=False")
    n_batches = steps_per_epoch(packed, batch_size, drop_last)
    order = np.resize(epoch_order(v, seed, epoch, shuffle), n_batches * batch_size)  # cycles
    valid = np.arange(n_batches * batch_size) < v

    def produce(b: int) -> dict[str, np.ndarray]:
        sl = slice(b * batch_size, (b + 1) * batch_size)
        batch = make_batch(packed, order[sl], n_input, np.random.default_rng([seed, epoch, 1, b]), n_gt)
        batch["valid"] = valid[sl].copy()
        chex.assert_shape(batch["partial"], (batch_size, n_input, 3))
        chex.assert_shape(batch["complete"], (batch_size, n_gt or g, 3))
        return batch

    if prefetch <= 0:
        for b in range(start, n_batches):
            yield produce(b)
        return
    yield from _prefetched(produce, range(start, n_batches), prefetch)


def _prefetched(produce, items, depth: int):
    """Runs ``produce`` over ``items`` on a daemon thread, ``depth`` results ahead; re-raises
    the thread's exception here; stops the thread when the consumer stops early."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for i in items:
                if not put(("ok", produce(i))):
                    return
            put(("ok", done))
        except BaseException as e:  # handed to the consumer, raised there
            put(("err", e))

    thread = threading.Thread(target=work, daemon=True, name="batch-prefetch")
    thread.start()
    try:
        while True:
            kind, item = q.get()
            if kind == "err":
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)
