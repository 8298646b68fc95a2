"""The GAN's frozen-encoder features, kept in the run folder so that a resume skips encoding.

Encoding every training pair is most of a GAN run's start-up on a CPU (about 10 minutes for
4096 pairs on 2 cores). The features depend only on the frozen encoder and on its exact input
clouds, so the cache is keyed by a digest of both: any other encoder, seed, pair subset, mask
setting or data gives another key, and the features are computed afresh.
"""

from __future__ import annotations

import hashlib
import pathlib
import sys
import zipfile
from collections.abc import Callable

import numpy as np

from dpcgjax.train.checkpoints import write_atomic

FILE = "features.npz"


def inputs_key(params_sha256: str, model: dict, arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 of the encoder (its parameter digest and model config) and of its inputs."""
    h = hashlib.sha256(f"{params_sha256};{sorted(model.items())!r};".encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read(path: pathlib.Path, key: str) -> dict[str, np.ndarray] | None:
    """The cached arrays when `path` holds `key`'s; None when absent, stale or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return None
            return {k: f[k] for k in f.files if k != "key"}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # a torn or foreign file is recomputed, never trusted


def _write(path: pathlib.Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Through a temporary file renamed over `path` (`write_atomic`): an interrupted write
    leaves no cache, and a link planted at `path` is replaced, not followed."""
    write_atomic(path, lambda f: np.savez(f, key=np.array(key), **arrays))


def cached(
    folder: str | pathlib.Path | None,
    key: str,
    compute: Callable[[], dict[str, np.ndarray]],
) -> tuple[dict[str, np.ndarray], bool]:
    """`compute()`'s arrays, read from `folder/features.npz` when it holds `key`'s.

    Returns (arrays, True when read from the cache). With `folder` None nothing is cached.
    A failed write (a full disk, a read-only folder) costs the next resume its shortcut only.
    """
    if folder is None:
        return compute(), False
    path = pathlib.Path(folder) / FILE
    hit = _read(path, key)
    if hit is not None:
        return hit, True
    arrays = compute()
    try:
        _write(path, key, arrays)
    except OSError as e:
        print(f"[train-gan] the features were not cached in {path}: {e}", file=sys.stderr)
    return arrays, False
