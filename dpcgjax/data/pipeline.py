"""Fixed-shape numpy batches from a `PackedSplit`, for jit steps that must never recompile.

Every batch of every epoch has the same shapes. Shuffling and resampling are pure functions
of (seed, epoch, batch index), so a resumed run sees the batches an uninterrupted one saw,
and the background prefetch thread cannot change what comes out.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator

import chex
import numpy as np

from dpcgjax.data.pcn import PackedSplit
from dpcgjax.points import pad_with_mask, resample

# resample and pad_with_mask live in dpcgjax.points (numpy only); callers may import them here too.
__all__ = [
    "batch_iterator",
    "epoch_order",
    "make_batch",
    "pad_with_mask",
    "resample",
    "steps_per_epoch",
]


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
    partial = np.stack([resample(packed.partial(i), n_input, rng) for i in index]).astype(
        np.float32
    )
    if n_gt is None:
        complete = np.asarray(packed.complete[models], dtype=np.float32)
    else:
        g = packed.complete.shape[1]
        complete = np.stack(
            [packed.complete[m][np.sort(rng.choice(g, n_gt, replace=False))] for m in models]
        ).astype(np.float32)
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
        raise ValueError(
            f"the split has {v} views, fewer than batch_size={batch_size}; lower the "
            "batch size or pass drop_last=False"
        )
    n_batches = steps_per_epoch(packed, batch_size, drop_last)
    order = np.resize(epoch_order(v, seed, epoch, shuffle), n_batches * batch_size)  # cycles
    valid = np.arange(n_batches * batch_size) < v

    def produce(b: int) -> dict[str, np.ndarray]:
        sl = slice(b * batch_size, (b + 1) * batch_size)
        batch = make_batch(
            packed, order[sl], n_input, np.random.default_rng([seed, epoch, 1, b]), n_gt
        )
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
