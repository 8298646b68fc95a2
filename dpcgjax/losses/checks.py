"""Input checks and block padding shared by the set distances (EMD, chamfer).

Shape checks always run; NaN/inf checks run only on concrete (non-traced) inputs, so a call
inside jit stays free of host syncs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(a) -> bool:
    """True unless `a` is a tracer (inside jit, grad or vmap)."""
    return not isinstance(a, jax.core.Tracer)


def check_cloud(name: str, a, prefix: str = "", finite: bool = True) -> jnp.ndarray:
    """Checks one batch of clouds a: [B, N, 3]; returns it as a float jnp array.

    Args:
      name: the argument's name in messages; prefix: e.g. "emd: ", put before each message.
      finite: also check for NaN/inf (False: the caller checks the valid points,
        `check_finite`).
    Raises:
      ValueError: rank other than 3, last dim not 3, B or N zero, NaN/inf (concrete only).
    """
    concrete = is_concrete(a)  # before jnp.asarray: inside jit it would stage a constant
    a = np.asarray(a) if concrete else a
    shape = tuple(a.shape)
    if a.ndim != 3:
        raise ValueError(f"{prefix}{name} must have shape [B, N, 3] (rank 3), got shape {shape}")
    if a.shape[-1] != 3:
        raise ValueError(
            f"{prefix}{name} must have 3 coordinates in its last dim, got shape {shape}"
        )
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(
            f"{prefix}{name} is an empty cloud batch (shape {shape}); "
            "need B >= 1 clouds of N >= 1 points"
        )
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.float32)
    if finite:
        check_finite(name, a, None, prefix)
    return jnp.asarray(a)


def check_finite(name: str, a, mask=None, prefix: str = "") -> None:
    """Raises ValueError if the points of a: [B, N, 3] that mask: [B, N] (None: all) keeps
    hold NaN or inf; padding (mask False) may hold anything. Concrete inputs only."""
    if not (is_concrete(a) and (mask is None or is_concrete(mask))):
        return
    bad = ~np.isfinite(np.asarray(a)).all(axis=-1)
    if mask is not None:
        bad &= np.asarray(mask, bool)
    if bad.any():
        raise ValueError(f"{prefix}{name} contains NaN or inf coordinates; clean the clouds first")


def check_batches(x: jnp.ndarray, y: jnp.ndarray, prefix: str = "") -> None:
    """Raises ValueError unless the checked clouds x, y have the same batch size B."""
    if x.shape[0] != y.shape[0]:
        raise ValueError(
            f"{prefix}x and y must have the same batch size, got x {tuple(x.shape)} "
            f"and y {tuple(y.shape)}"
        )


def blocks(a: jnp.ndarray, size: int, value) -> jnp.ndarray:
    """[M, ...] -> [ceil(M / size), size, ...], padding axis 0 with `value`."""
    pad = (-a.shape[0]) % size
    if pad:
        a = jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1), constant_values=value)
    return a.reshape((a.shape[0] // size, size) + a.shape[1:])
