"""Scoring completions against ground truth: per-category EMD x10 and chamfer.

One place for the evaluation protocol (REFERENCE.md): per-category means first, then the mean
of those means. Validation in both pipelines and every experiment call `evaluate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from tqdm.auto import tqdm

from dpcgjax.data.pipeline import resample
from dpcgjax.data.synthetic import CATEGORIES
from dpcgjax.losses import chamfer, emd


@dataclass(frozen=True)
class EvalConfig:
    n_input: int = 2048  # partials are resampled to this size before the encoder
    eval_points: int | None = 2048  # EMD on random subsets of this size (None: full clouds)
    batch_size: int = 8
    seed: int = 0


def _subsample(points: np.ndarray, n: int | None, rng: np.random.Generator) -> np.ndarray:
    if n is None or len(points) <= n:
        return points
    return points[rng.choice(len(points), n, replace=False)]


def evaluate(
    predict: Callable[[np.ndarray], np.ndarray],
    partials: Sequence[np.ndarray],
    completes: Sequence[np.ndarray] | np.ndarray,
    labels: Sequence[int] | np.ndarray,
    cfg: EvalConfig,
    *,
    progress: bool = False,
    desc: str = "eval",
) -> dict:
    """Completes every partial and scores it against its ground truth.

    Args:
      predict: [B, n_input, 3] float32 -> dense [B, K, 3]; called with a fixed B (the last
        batch is padded by repetition, so it compiles once).
      partials: variable-size partial clouds [K_i, 3].
      completes: ground truth clouds [N, 3] each.
      labels: category index (into `CATEGORIES`) per item.
    Returns:
      `{"emd_x10", "cd_paper_x1e3", "cd_l1_x1e3", "per_category": {name: {...}}}`, where the
      top-level figures are means of the per-category means.
    """
    rng = np.random.default_rng(cfg.seed)
    n = len(partials)
    inputs = np.stack([resample(p, cfg.n_input, rng) for p in partials]).astype(np.float32)
    emds, cd_p, cd_l1 = [], [], []
    bs = cfg.batch_size
    for start in tqdm(range(0, n, bs), desc=desc, disable=not progress, leave=False):
        idx = np.arange(start, min(start + bs, n))
        padded = np.concatenate([idx, np.full(bs - len(idx), idx[-1])])
        dense = np.asarray(predict(inputs[padded]))[: len(idx)]
        gt = np.stack([completes[i] for i in idx]).astype(np.float32)
        cd_p.append(np.asarray(chamfer(dense, gt, variant="paper")))
        cd_l1.append(np.asarray(chamfer(dense, gt, variant="l1")))
        m = cfg.eval_points
        d_sub = np.stack([_subsample(d, m, rng) for d in dense])
        g_sub = np.stack([_subsample(g, m if m else len(d), rng) for g, d in zip(gt, dense)])
        emds.append(np.asarray(emd(d_sub, g_sub)))
    per_item = {
        "emd_x10": np.concatenate(emds) * 10.0,
        "cd_paper_x1e3": np.concatenate(cd_p) * 1e3,
        "cd_l1_x1e3": np.concatenate(cd_l1) * 1e3,
    }
    return summarise(per_item, np.asarray(labels))


def summarise(per_item: dict[str, np.ndarray], labels: np.ndarray) -> dict:
    """Per-category means, then the mean of the category means (the field's convention)."""
    per_cat: dict[str, dict] = {}
    for c in np.unique(labels):
        sel = labels == c
        per_cat[CATEGORIES[int(c)]] = {k: float(v[sel].mean()) for k, v in per_item.items()} | {"n": int(sel.sum())}
    out = {k: float(np.mean([pc[k] for pc in per_cat.values()])) for k in per_item}
    out["per_category"] = per_cat
    return out
