"""Exact eq. 7 by scipy's linear_sum_assignment on the host (works under jit; no gradient)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from dpcgjax import hostcall

# ----------------------------------------------------------------------------- exact


def _lsa_pair(x: np.ndarray, y: np.ndarray) -> np.float32:
    """Exact eq. 7 of one pair with scipy's LSA in float64: x, y [N, 3] -> scalar."""
    cost = cdist(np.asarray(x, np.float64), np.asarray(y, np.float64))
    if not np.isfinite(cost).all():  # traced NaN/inf input: NaN out, as the Sinkhorn path gives
        return np.float32(np.nan)
    rows, cols = linear_sum_assignment(cost)
    return np.float32(cost[rows, cols].mean())


def _lsa_host(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Exact eq. 7 per pair: x, y [B, N, 3] -> [B] float32. The pairs of a batch run on a
    thread per core: scipy's LSA releases the GIL, and each pair's value is the same either way."""
    workers = min(x.shape[0], os.cpu_count() or 1)
    if workers <= 1:
        return np.array([_lsa_pair(a, b) for a, b in zip(x, y)], np.float32)
    with ThreadPoolExecutor(workers) as pool:
        return np.array(list(pool.map(_lsa_pair, x, y)), np.float32)


def exact_emd(x, y) -> jnp.ndarray:
    """Exact EMD by scipy's `linear_sum_assignment` through `jax.pure_callback` (works under
    jit; no gradient). O(N^3) on the host: ~0.1 s at 1024, ~0.7 s at 2048, minutes at 16384.
    x, y: [B, N, 3] -> [B]."""
    out = jax.ShapeDtypeStruct((x.shape[0],), jnp.float32)
    return hostcall.pure_callback(
        _lsa_host, out, lax.stop_gradient(x), lax.stop_gradient(y), vmap_method="sequential"
    )
