"""The whole of Fig. 1 in one readable place: partial -> encoder -> (G) -> decoder -> dense.

Every experiment, the training pipelines' validation and the user API go through these pure
functions, never through a copy of the forward pass, and batch their clouds with `map_batches`.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from dpcgjax.config import GANConfig, ModelConfig
from dpcgjax.models.autoencoder import AutoEncoder
from dpcgjax.models.generator import Generator

KNN = 16  # keep_observed: nearest completion points each scan point may replace
# fit_scan: the steps t of z = x + t (G(x) - x) tried, chosen on the validation split (0 and
# 0.25 fit depth views but pull masked inputs away from G's completion).
FIT_STEPS = (0.5, 0.75, 1.0)


def encode(
    ed_params, model_cfg: ModelConfig, points: jnp.ndarray, mask: jnp.ndarray | None = None
) -> jnp.ndarray:
    """points [B, N, 3] (mask [B, N]) -> GFV [B, D]."""
    return AutoEncoder(model_cfg).apply(
        {"params": ed_params}, points, mask, method=AutoEncoder.encode
    )


def decode(ed_params, model_cfg: ModelConfig, gfv: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """GFV [B, D] -> (coarse [B, M, 3], dense [B, M * g^2, 3])."""
    return AutoEncoder(model_cfg).apply({"params": ed_params}, gfv, method=AutoEncoder.decode)


def decode_coarse(ed_params, model_cfg: ModelConfig, gfv: jnp.ndarray) -> jnp.ndarray:
    """GFV [B, D] -> coarse [B, M, 3]; under jit the dense fold it does not use is dropped."""
    return decode(ed_params, model_cfg, gfv)[0]


def generate(g_params, gan_cfg: GANConfig, gfv: jnp.ndarray) -> jnp.ndarray:
    """x [B, D] -> G(x) [B, D] (paper Fig. 2)."""
    return Generator(gan_cfg, gfv.shape[-1]).apply({"params": g_params}, gfv)


def scan_distance(points: jnp.ndarray, mask: jnp.ndarray | None, cloud: jnp.ndarray) -> jnp.ndarray:
    """points [B, N, 3] (mask [B, N]), cloud [B, M, 3] -> [B]: the mean distance from each
    scan point to its nearest cloud point, one cloud at a time ([N, M] distances, not B x that)."""
    w = jnp.ones(points.shape[:2], points.dtype) if mask is None else mask.astype(points.dtype)

    def one(args):
        p, wi, c = args
        d2 = jnp.sum(p**2, -1)[:, None] - 2.0 * p @ c.T + jnp.sum(c**2, -1)[None, :]
        near = jnp.sqrt(jnp.maximum(jnp.min(d2, -1), 0.0))
        return jnp.sum(near * wi) / jnp.maximum(jnp.sum(wi), 1.0)

    return jax.lax.map(one, (points, w, cloud))


@partial(jax.jit, static_argnames=("model_cfg", "gan_cfg", "fit_steps"))
def complete_batch(
    ed_params,
    g_params,
    points: jnp.ndarray,
    mask: jnp.ndarray | None = None,
    *,
    model_cfg: ModelConfig,
    gan_cfg: GANConfig | None = None,
    fit_steps: tuple[float, ...] | None = None,
) -> dict:
    """Completes a batch of normalised partial clouds.

    N-DPC when `g_params` is None (ED alone), DPCG-Net (ED + G) otherwise. With `fit_steps`
    (DPCG-Net only), each cloud decodes z = x + t (G(x) - x) for every t given and keeps the
    completion that lies nearest its own scan (`scan_distance`): G's full step helps most where
    much is missing, a part step where the scan already shows most of the shape. The output is
    still the decoder's alone; no scan point is copied into it.

    Args:
      points: [B, N, 3] partial clouds in the training frame (PCN-normalised).
      mask: optional [B, N] bool, False for padding.
      fit_steps: the steps t tried (`FIT_STEPS`), or None for G(x) itself.
    Returns:
      dict with `gfv` [B, D] (after G for DPCG-Net), `coarse` [B, M, 3], `dense` [B, M g^2, 3],
      and with `fit_steps` also `step` [B], the t each cloud kept.
    """
    x = encode(ed_params, model_cfg, points, mask)
    if g_params is None:
        coarse, dense = decode(ed_params, model_cfg, x)
        return {"gfv": x, "coarse": coarse, "dense": dense}
    gx = generate(g_params, gan_cfg, x)
    if fit_steps is None:
        coarse, dense = decode(ed_params, model_cfg, gx)
        return {"gfv": gx, "coarse": coarse, "dense": dense}
    steps = jnp.asarray(fit_steps, x.dtype)
    outs = [decode(ed_params, model_cfg, x + t * (gx - x)) for t in fit_steps]
    dist = jnp.stack([scan_distance(points, mask, dense) for _, dense in outs])  # [T, B]
    best = jnp.argmin(dist, 0)
    pick = lambda a: jnp.take_along_axis(a, best.reshape((1, -1) + (1,) * (a.ndim - 2)), 0)[0]
    coarse = pick(jnp.stack([c for c, _ in outs]))
    dense = pick(jnp.stack([d for _, d in outs]))
    gfv = x + steps[best][:, None] * (gx - x)
    return {"gfv": gfv, "coarse": coarse, "dense": dense, "step": steps[best]}


def map_batches(
    fn: Callable[[np.ndarray], np.ndarray],
    inputs: np.ndarray,
    batch_size: int,
    *,
    progress: bool = False,
    desc: str = "",
) -> np.ndarray:
    """Applies `fn` to fixed-size batches of `inputs` and concatenates what it returns.

    The last batch is padded by repeating its last item, and the padding is dropped from the
    output, so a jitted `fn` sees one shape and compiles once per batch size.

    Args:
      fn: [batch_size, ...] -> [batch_size, ...] (a numpy or jax array).
      inputs: [K, ...], K >= 1.
      batch_size: items per call of `fn`.
      progress: show a tqdm bar over the batches, labelled `desc`.

    Returns:
      [K, ...] numpy array: row i is fn's output for inputs[i].
    """
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    n = len(inputs)
    if n == 0:
        raise ValueError("map_batches got no inputs; expected at least one item")
    out = []
    for start in tqdm(range(0, n, batch_size), desc=desc, disable=not progress, leave=False):
        idx = np.arange(start, min(start + batch_size, n))
        padded = np.concatenate([idx, np.full(batch_size - len(idx), idx[-1])])
        out.append(np.asarray(fn(inputs[padded]))[: len(idx)])
    return np.concatenate(out)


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
    dense, observed = np.asarray(dense), np.asarray(observed)
    if dense.ndim != 2 or dense.shape[1] != 3 or observed.ndim != 2 or observed.shape[1] != 3:
        raise ValueError(
            f"keep_observed expects [n, 3] and [K, 3] clouds, got {list(dense.shape)} and "
            f"{list(observed.shape)}"
        )
    observed = np.unique(observed, axis=0)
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
