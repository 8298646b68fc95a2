"""The public `emd`: input checks, method choice by mode and size, typed results."""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dpcgjax.losses.checks import check_batches, check_cloud, is_concrete
from dpcgjax.losses.emd.certified import certified_batch
from dpcgjax.losses.emd.exact import exact_emd
from dpcgjax.losses.emd.options import (
    EXACT_MAX,
    METHODS,
    MODES,
    OPTIONS,
    eps_schedule,
    option_names,
    options_for,
)
from dpcgjax.losses.emd.sinkhorn import sinkhorn_emd
from dpcgjax.losses.emd.sparse import sparse_batch


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["value", "lower", "upper", "rounds", "converged", "brackets"],
    meta_fields=["method"],
)
@dataclasses.dataclass(frozen=True)
class EMDResult:
    """EMD of a batch, with what the method that ran knows about it (a pytree).

    Attributes:
      value: [B] the figure `emd` returns.
      lower, upper: [B] a certified bracket, lower <= EMD <= upper (exact: both the value;
        nan where a method computes none).
      method: the method that ran: "exact", "certified", "sparse" or "sinkhorn".
      rounds: [B] int, the certified solver's rounds of column generation (1: solved
        through merged duplicates) or the Sinkhorn's sweeps; None for exact and sparse.
      converged: [B] bool, the bracket within the certified solver's `gap` (exact: True);
        None for the methods with no target.
      brackets: the certified solver's `Bracket` per pair (its permutation and prices),
        else ().

    It unpacks as `value, lower, upper = result`, the tuple it used to be.
    """

    value: jax.Array
    lower: jax.Array
    upper: jax.Array
    method: str = "exact"
    rounds: Any = None
    converged: Any = None
    brackets: tuple = ()

    def __iter__(self):
        return iter((self.value, self.lower, self.upper))

    def __getitem__(self, i):
        return (self.value, self.lower, self.upper)[i]

    def __len__(self) -> int:
        return 3

    @property
    def gap(self) -> jax.Array:
        """[B] the relative bracket (upper - lower) / upper."""
        return (self.upper - self.lower) / jnp.maximum(self.upper, 1e-30)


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


def _candidates(mode: str, method: str) -> tuple[str, ...]:
    """The solvers a call may run: an explicit method, or those "auto" picks between (eval:
    exact, certified, and the Sinkhorn under jit; train: the Sinkhorn)."""
    if method != "auto":
        return (method,)
    return ("sinkhorn",) if mode == "train" else ("exact", "certified", "sinkhorn")


def resolve_options(mode: str, method: str, options: dict) -> dict:
    """Each solver the call may run -> its options (`options_for`), from the keyword
    options that apply to it; raises on a name no such solver takes, or a bad value."""
    if mode not in MODES:
        raise ValueError(f"emd: mode must be one of {MODES}, got {mode!r}")
    if method not in METHODS:
        raise ValueError(f"emd: method must be one of {METHODS}, got {method!r}")
    if mode == "train" and method in ("sparse", "certified", "exact"):
        raise ValueError(
            f"mode='train' needs a gradient: method must be 'sinkhorn' or 'auto', got {method!r}"
        )
    solvers = _candidates(mode, method)
    known = set().union(*(option_names(m) for m in solvers))
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(
            f"emd: unknown EMD option(s) {unknown} for method={method!r}, mode={mode!r}; "
            f"valid options are {sorted(known)}"
        )
    return {
        m: options_for(m, mode, **{k: v for k, v in options.items() if k in option_names(m)})
        for m in solvers
        if m in OPTIONS
    }


def emd(
    x,
    y,
    *,
    mode: str = "eval",
    return_bounds: bool = False,
    method: str = "auto",
    exact_max: int = EXACT_MAX,
    **options,
):
    """Earth mover's distance of eq. 7 for a batch of equal-size clouds.

        EMD(P1, P2) = min_phi 1/|P1| sum_x ||x - phi(x)||_2, phi a bijection  (eq. 7)

    Args:
      x, y: [B, N, 3] numpy or jax arrays, the same B and N.
      mode: "eval" (the metric: accurate, no gradient) or "train" (the loss: a short
        Sinkhorn schedule with an envelope-theorem gradient; `emd(x, y, mode="train")`).
      return_bounds: return an `EMDResult` (value, bounds, method, rounds, convergence)
        instead of the [B] values.
      method: "auto" (eval: exact up to `exact_max` points, certified above, the Sinkhorn's
        lower bound under jit; train: the Sinkhorn), "exact", "certified", "sparse" or
        "sinkhorn".
      exact_max: with "auto" in eval, the N up to which scipy's exact LSA runs.
      **options: fields of the options of the solver(s) the call may run
        (`SinkhornOptions`, `SparseOptions`, `CertifiedOptions`), e.g. gap=0.005,
        eps_end=1e-3, tile_threshold=1024.
    Returns:
      [B] EMD values, or an `EMDResult` with return_bounds.
      Eval: the exact value up to `exact_max` points; above it the certified solver's upper
      bound, the cost of a real matching, within `gap` (1 %) of a feasible dual's bound (a
      RuntimeWarning where it is not). Train: the entropic dual (biased high by the entropy
      at eps_end; ranks like EMD).

    Raises:
      ValueError: bad shapes, empty clouds, NaN/inf, unknown options or values, or a host
        method (sparse, certified) called on traced (jitted or differentiated) inputs.
    """
    x, y = validate_pair(x, y)
    opts = resolve_options(mode, method, options)
    if exact_max < 0:
        raise ValueError(f"emd: exact_max must be >= 0, got {exact_max}")
    n = x.shape[1]
    traced = not (is_concrete(x) and is_concrete(y))
    if method == "auto":
        method = "sinkhorn" if mode == "train" else ("exact" if n <= exact_max else "certified")
        if method == "certified" and traced:
            method = "sinkhorn"  # the certified solver runs on the host between jitted stages
    if method in ("sparse", "certified") and traced:
        raise ValueError(
            f"emd: method={method!r} builds its candidate sets on the host and needs concrete "
            "arrays; call emd outside jit, use method='sinkhorn' or 'exact' inside jit, or "
            "mode='train' for a gradient"
        )
    result = _solve(method, x, y, opts.get(method), return_bounds)
    if method != "sinkhorn" or opts["sinkhorn"].readout == "lower":
        stopped = {k: _no_gradient(getattr(result, k), x, y) for k in ("value", "lower", "upper")}
        result = dataclasses.replace(result, **stopped)
    return result if return_bounds else result.value


def _solve(method: str, x, y, opts, return_bounds: bool) -> EMDResult:
    b = x.shape[0]
    if method == "exact":
        value = exact_emd(x, y)
        return EMDResult(value, value, value, "exact", converged=jnp.ones(b, bool))
    if method == "sparse":
        # Always bracket the sparse value: its lower bound is certified but can be loose where
        # the candidate sets miss the optimal matching (seen on completions at 16384 points:
        # [0.0064, 0.0559] for a car whose 2048-point exact EMD is 0.050), so a wide bracket
        # must not pass silently.
        value, lower, upper = sparse_batch(x, y, opts, True)
        _warn_if_loose(np.asarray(lower), np.asarray(upper))
        return EMDResult(value, lower, upper, "sparse")
    if method == "certified":
        value, lower, upper, brackets = certified_batch(x, y, opts)
        rounds = jnp.asarray([br.rounds for br in brackets], jnp.int32)
        converged = jnp.asarray(
            [br.upper - br.lower <= opts.gap * br.upper * (1 + 1e-9) for br in brackets]
        )
        return EMDResult(value, lower, upper, "certified", rounds, converged, tuple(brackets))
    value, lower, upper = sinkhorn_emd(x, y, opts, return_bounds)
    rounds = jnp.full(b, len(eps_schedule(opts)), jnp.int32)
    return EMDResult(value, lower, upper, "sinkhorn", rounds)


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
            stacklevel=4,
        )
