"""Scoring completions against ground truth: per-category EMD x10 and chamfer.

One place for the evaluation protocol: per-category means first, then the mean of those
means. Validation in both pipelines and every experiment call `evaluate`; the masked test
inputs of the paper's section IV-B come from `masked_inputs`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dpcgjax import metrics
from dpcgjax.completion import map_batches
from dpcgjax.data.partials import mask_partial, viewpoint_crop
from dpcgjax.data.pipeline import resample
from dpcgjax.data.synthetic import CATEGORIES
from dpcgjax.losses.emd.options import EXACT_MAX

# What `evaluate` reports per item and per category, as `dpcgjax.metrics` names them.
SCORES = ("emd_x10", "cd_paper_x1e3", "cd_l1_x1e3")
MASK_METHODS = {"nearest": mask_partial, "viewpoint": viewpoint_crop}


@dataclass(frozen=True)
class EvalConfig:
    n_input: int = 2048  # partials are resampled to this size before the encoder
    eval_points: int | None = 2048  # EMD on random subsets of this size (None: full clouds)
    batch_size: int = 8
    seed: int = 0


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """`n` of the cloud's points drawn by `rng` without replacement (all of them, in order,
    where it has at most `n`)."""
    if len(points) <= n:
        return points
    return points[rng.choice(len(points), n, replace=False)]


def emd_points(eval_points: int | None, n_pred: int, n_gt: int) -> int:
    """Size of the EMD subsets: `eval_points`, capped by both clouds (EMD is a bijection, so
    both sides need the same size; None means as many as the smaller cloud has)."""
    cap = min(n_pred, n_gt)
    return cap if eval_points is None else min(eval_points, cap)


def emd_protocol(eval_points: int | None) -> dict:
    """How `evaluate` scores EMD at `eval_points`, recorded beside each table:
    {"points": the subset size (None: the full clouds), "solver": "exact" (scipy LSA, up to
    the default `exact_max` points) or "sparse" (the multiscale Sinkhorn's lower bound)}."""
    exact = eval_points is not None and eval_points <= EXACT_MAX
    return {"points": eval_points, "solver": "exact" if exact else "sparse"}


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
      cfg: input size, EMD subset size (`emd_points`), batch size and seed.

    Returns:
      `{"emd_x10", "cd_paper_x1e3", "cd_l1_x1e3", "per_category": {name: {...}}}`, where the
      top-level figures are means of the per-category means (`metrics.per_category_mean`)
      and each category also holds its item count `n`.
    """
    dense, rng = complete_items(predict, partials, cfg, progress=progress, desc=desc)
    return _summarise(score_items(dense, completes, cfg, rng), np.asarray(labels))


def complete_items(
    predict: Callable[[np.ndarray], np.ndarray],
    partials: Sequence[np.ndarray],
    cfg: EvalConfig,
    *,
    progress: bool = False,
    desc: str = "eval",
) -> tuple[np.ndarray, np.random.Generator]:
    """(dense completions [M, K, 3], the rng that drew the inputs): every partial resampled to
    `cfg.n_input` by one rng seeded by `cfg.seed`, in order, then completed in batches. The rng
    goes on to draw `score_items`' EMD subsets, as `evaluate` does."""
    rng = np.random.default_rng(cfg.seed)
    inputs = np.stack([resample(p, cfg.n_input, rng) for p in partials]).astype(np.float32)
    return map_batches(predict, inputs, cfg.batch_size, progress=progress, desc=desc), rng


def score_items(
    dense: np.ndarray,
    completes: Sequence[np.ndarray] | np.ndarray,
    cfg: EvalConfig,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """{score name: [M]} of each completion dense[i] [K, 3] against completes[i], `SCORES`
    each; the EMD on random `emd_points` subsets drawn by `rng`, batch by batch."""
    scores: dict[str, list] = {name: [] for name in SCORES}
    for start in range(0, len(dense), cfg.batch_size):
        pred = dense[start : start + cfg.batch_size]
        gt = np.stack([completes[i] for i in range(start, start + len(pred))]).astype(np.float32)
        scores["cd_paper_x1e3"].append(np.asarray(metrics.cd_paper_x1e3(pred, gt)))
        scores["cd_l1_x1e3"].append(np.asarray(metrics.cd_l1_x1e3(pred, gt)))
        m = emd_points(cfg.eval_points, pred.shape[1], gt.shape[1])
        # every prediction's subset first, then the ground truths': the rng order of the
        # committed results
        pred_sub = np.stack([subsample(d, m, rng) for d in pred])
        gt_sub = np.stack([subsample(g, m, rng) for g in gt])
        scores["emd_x10"].append(np.asarray(metrics.emd_x10(pred_sub, gt_sub)))
    return {name: np.concatenate(v) for name, v in scores.items()}


def _summarise(per_item: dict[str, np.ndarray], labels: np.ndarray) -> dict:
    """Per-category means in `CATEGORIES` order, then the mean of the category means."""
    names = [CATEGORIES[int(c)] for c in labels]
    order = [CATEGORIES[int(c)] for c in np.unique(labels)]
    out: dict = {}
    per_cat: dict[str, dict] = {c: {} for c in order}
    for key, values in per_item.items():
        by_cat, out[key] = metrics.per_category_mean(values, names)
        for c in order:
            per_cat[c][key] = by_cat[c]
    for c in order:
        per_cat[c]["n"] = names.count(c)
    out["per_category"] = per_cat
    return out


def masked_inputs(
    completes: Sequence[np.ndarray], ratio: float, seed: int = 0, method: str = "nearest"
) -> list[np.ndarray]:
    """The masking test's inputs (paper IV-B): each ground truth [N, 3] without the
    round(ratio * N) points nearest a random point (`nearest`), or nearest a random viewpoint
    (`viewpoint`, PF-Net/PoinTr).

    The rng is seeded by (seed, round(100 * ratio)), so every ratio has its own masks and a
    ratio such as 0.29 (28.999... * 100) does not share 0.28's.
    """
    if method not in MASK_METHODS:
        raise ValueError(f"method must be one of {sorted(MASK_METHODS)}, got {method!r}")
    rng = np.random.default_rng([seed, int(round(ratio * 100))])
    fn = MASK_METHODS[method]
    return [fn(c, ratio, rng) for c in completes]
