"""The data a run reads: its dataset root (`resolve_data`) and its validation items
(`validation_items`), shared by the trainers and the experiments."""

from __future__ import annotations

import pathlib

import numpy as np

from dpcgjax.config import EDConfig
from dpcgjax.data.pcn import PackedSplit


def validation_items(packed: PackedSplit, n_val: int | None, seed: int = 0):
    """(partials, completes, labels) of the first view of every model (or n_val models,
    stratified over categories) of a split."""
    first_view = {}
    for v in range(len(packed)):
        first_view.setdefault(int(packed.partial_model[v]), v)
    models = np.array(sorted(first_view))
    labels = packed.labels[models]
    if n_val is not None and n_val < len(models):
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(models))
        # round-robin over categories so every category is represented
        chosen, per_cat = [], {}
        for i in order:
            per_cat.setdefault(int(labels[i]), []).append(i)
        while len(chosen) < n_val:
            for c in sorted(per_cat):
                if per_cat[c] and len(chosen) < n_val:
                    chosen.append(per_cat[c].pop())
        models = models[np.sort(chosen)]
        labels = packed.labels[models]
    partials = [packed.partial(first_view[int(m)]) for m in models]
    completes = packed.complete[models]
    return partials, completes, labels


def resolve_data(cfg: EDConfig) -> pathlib.Path:
    """The dataset root: the configured one, or the embedded synthetic set (built if absent)."""
    from dpcgjax.data.build import ensure_dataset

    if cfg.data.root is not None:
        root = pathlib.Path(cfg.data.root)
        if not root.exists():
            raise FileNotFoundError(f"dataset root {root} does not exist (expected the PCN layout)")
        return root
    return ensure_dataset(None, per_category=cfg.data.per_category, seed=cfg.data.seed)
