"""The public `emd`: input checks, method choice by mode and size, typed results."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpcgjax.losses.checks import check_batches, check_cloud, is_concrete
from dpcgjax.losses.emd.certified import certified_batch
from dpcgjax.losses.emd.exact import exact_emd
from dpcgjax.losses.emd.options import MODES, EMDOptions, options_for
from dpcgjax.losses.emd.sinkhorn import sinkhorn_emd
from dpcgjax.losses.emd.sparse import _sparse_batch


class EMDResult(NamedTuple):
    """EMD of a batch with its certified bracket, each [B]: lower <= EMD <= upper.

    value is the figure `emd` returns: exact where lower == upper; otherwise as documented for
    the method that ran (nan bounds where a method computes none).
    """

    value: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray


def validate_pair(x, y) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Checks two batches of clouds at the boundary; returns them as float arrays.

    Raises:
      ValueError: rank other than 3, last dim not 3, unequal B or N, empty clouds, or NaN/inf
        in concrete (non-traced) inputs.
    """
    x, y = check_cloud("x", x, "emd: "), check_cloud("y", y, "emd: ")
    check_batches(x, y, "emd: ")
    if x.shape[1] != y.shape[1]:
        raise ValueError(
            f"emd: eq. 7 matches equal-size clouds one-to-one, got N={x.shape[1]} (x) and "
            f"N={y.shape[1]} (y); subsample the larger cloud first"
        )
    return x, y


def _resolve(mode: str, options: dict) -> EMDOptions:
    opts = options_for(mode, **options)
    if mode == "train" and opts.method in ("sparse", "certified", "exact"):
        raise ValueError(
            "mode='train' needs a gradient: method must be 'sinkhorn' or 'auto', "
            f"got {opts.method!r}"
        )
    return opts


def emd(x, y, *, mode: str = "eval", return_bounds: bool = False, **options):
    """Earth mover's distance of eq. 7 for a batch of equal-size clouds.

        EMD(P1, P2) = min_phi 1/|P1| sum_x ||x - phi(x)||_2, phi a bijection  (eq. 7)

    Args:
      x, y: [B, N, 3] numpy or jax arrays, the same B and N.
      mode: "eval" (the metric: accurate, no gradient) or "train" (the loss: a short
        Sinkhorn schedule with an envelope-theorem gradient; `emd(x, y, mode="train")`).
      return_bounds: also return a certified lower and upper bound per pair.
      **options: any `EMDOptions` field, overriding the mode's preset (e.g. method="sinkhorn",
        eps_end=1e-3, sweeps=20, tile_threshold=1024).
    Returns:
      [B] EMD values, or an `EMDResult(value, lower, upper)`, each [B], with return_bounds.
      Eval: the exact value up to `exact_max` points; above it the certified solver's upper
      bound, the cost of a real matching, within `gap` (1 %) of a feasible dual's bound.
      Train: the entropic dual (biased high by the entropy at eps_end; ranks like EMD).

    Raises:
      ValueError: bad shapes, empty clouds, NaN/inf, unknown options, or the host-side
        sparse method called on traced (jitted) inputs.
    """
    if mode not in MODES:
        raise ValueError(f"emd: mode must be one of {MODES}, got {mode!r}")
    x, y = validate_pair(x, y)
    opts = _resolve(mode, options)
    n = x.shape[1]
    traced = not (is_concrete(x) and is_concrete(y))
    method = opts.method
    if method == "auto":
        method = (
            "sinkhorn" if mode == "train" else ("exact" if n <= opts.exact_max else "certified")
        )
        if method == "certified" and traced:
            method = "sinkhorn"  # the certified solver runs on the host between jitted stages
    if method in ("sparse", "certified") and traced:
        raise ValueError(
            f"emd: method={method!r} builds its candidate sets on the host and needs concrete "
            "arrays; call emd outside jit, or use method='sinkhorn' or 'exact' inside jit"
        )
    if method == "exact":
        value = exact_emd(x, y)
        out = (value, value, value)
    elif method == "sparse":
        # Always bracket the sparse value: its lower bound is certified but can be loose where
        # the candidate sets miss the optimal matching (seen on completions at 16384 points:
        # [0.0064, 0.0559] for a car whose 2048-point exact EMD is 0.050), so a wide bracket
        # must not pass silently.
        out = _sparse_batch(x, y, opts, True)
        _warn_if_loose(np.asarray(out[1]), np.asarray(out[2]))
    elif method == "certified":
        out = certified_batch(x, y, opts)
    else:
        out = sinkhorn_emd(x, y, opts, return_bounds)
    if method in ("exact", "sparse", "certified") or opts.readout == "lower":
        out = tuple(_no_gradient(v, x, y) for v in out)
    return EMDResult(*out) if return_bounds else out[0]


@jax.custom_vjp
def _no_gradient(value, x, y):
    """`value`, with a backward pass that raises: the eval readouts are computed from
    stop-gradient inputs, and silent zeros would be the worst answer to jax.grad."""
    return value


def _no_gradient_fwd(value, x, y):
    return value, None


def _no_gradient_bwd(_, ct):
    raise ValueError(
        "emd: mode='eval' (the exact, sparse, certified or lower-bound readout) has no gradient; "
        "differentiate emd(x, y, mode='train') instead"
    )


_no_gradient.defvjp(_no_gradient_fwd, _no_gradient_bwd)


GAP_WARN = 0.05  # relative (upper - lower) / upper above which the sparse value is flagged


def _warn_if_loose(lower: np.ndarray, upper: np.ndarray) -> None:
    gap = (upper - lower) / np.maximum(upper, 1e-12)
    if np.any(gap > GAP_WARN):
        worst = int(np.argmax(gap))
        warnings.warn(
            f"emd: the sparse solver's bracket is loose for {int((gap > GAP_WARN).sum())} of "
            f"{len(gap)} pairs "
            f"(worst: pair {worst}, lower {lower[worst]:.4g}, upper {upper[worst]:.4g}); the "
            "value returned is the "
            "lower bound. Use return_bounds=True, or EMD on random subsets of <= 2048 points "
            "(exact).",
            RuntimeWarning,
            stacklevel=3,
        )
