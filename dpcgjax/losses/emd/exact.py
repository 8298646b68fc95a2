"""Exact eq. 7 by scipy's linear_sum_assignment on the host (works under jit; no gradient)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from dpcgjax import hostcall

# ----------------------------------------------------------------------------- exact


def _lsa_host(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Exact eq. 7 per pair with scipy's LSA in float64: x, y [B, N, 3] -> [B] float32."""
    out = np.empty(x.shape[0], np.float32)
    for b in range(x.shape[0]):
        cost = cdist(np.asarray(x[b], np.float64), np.asarray(y[b], np.float64))
        if not np.isfinite(cost).all():  # traced NaN/inf input: NaN out, as the Sinkhorn path gives
            out[b] = np.nan
            continue
        rows, cols = linear_sum_assignment(cost)
        out[b] = cost[rows, cols].mean()
    return out


def exact_emd(x, y) -> jnp.ndarray:
    """Exact EMD by scipy's `linear_sum_assignment` through `jax.pure_callback` (works under
    jit; no gradient). O(N^3) on the host: ~0.1 s at 1024, ~0.7 s at 2048, minutes at 16384.
    x, y: [B, N, 3] -> [B]."""
    out = jax.ShapeDtypeStruct((x.shape[0],), jnp.float32)
    return hostcall.pure_callback(
        _lsa_host, out, lax.stop_gradient(x), lax.stop_gradient(y), vmap_method="sequential"
    )
