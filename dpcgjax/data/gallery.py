"""The dataset gallery: a figure of each category's complete clouds and the partials that the
build writes for them (`python -m dpcgjax.data gallery`)."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import numpy as np

from dpcgjax.data.build import LIDAR_VIEWS
from dpcgjax.data.kitti import lidar_partial
from dpcgjax.data.partials import depth_views
from dpcgjax.data.synthetic import CATEGORIES, SIZE_M, make_model, sample_params, subtype
from dpcgjax.viz import plot_clouds

_GALLERY_SEARCH = 60  # models per category searched for distinct sub-types


def dataset_gallery(
    path: str | pathlib.Path,
    seed: int = 0,
    n_partials: int = 2,
    categories: Sequence[str] | None = None,
    variety: str = "base",
    n_models: int = 1,
) -> pathlib.Path:
    """One row per category: `n_models` complete clouds, then partials of the first model.

    Model `i` is `make_model(category, [seed, category_index, i], variety=variety)`, the model
    `build` writes as index `i`. With several models a row shows the first model of each
    sub-type in build order (then the next models, up to `n_models`), so it shows what the
    generators vary. The
    partials are model 0's first `n_partials` depth views and, for the wide variety, its first
    LiDAR view: the views `build` writes for it.
    """
    if n_models < 1 or n_partials < 0:
        raise ValueError(
            f"dataset_gallery needs n_models >= 1 and n_partials >= 0, got "
            f"{n_models} and {n_partials}"
        )
    categories = tuple(CATEGORIES if categories is None else categories)
    rows, titles = [], []
    for name in categories:
        ci = CATEGORIES.index(name) if name in CATEGORIES else -1
        if ci < 0:
            raise ValueError(f"unknown category {name!r}; expected one of {CATEGORIES}")
        kinds = [
            subtype(name, sample_params(name, np.random.default_rng([seed, ci, i]), variety))
            for i in range(max(n_models, _GALLERY_SEARCH))
        ]
        chosen = [i for i, k in enumerate(kinds) if k not in kinds[:i]][:n_models]
        chosen += [i for i in range(len(kinds)) if i not in chosen][: n_models - len(chosen)]
        row, title = [], []
        for i in chosen:
            mesh, complete = make_model(name, [seed, ci, i], variety=variety)
            row.append(complete if n_models == 1 else complete[:: max(1, len(complete) // 4096)])
            one = n_models == 1
            title.append(
                f"{name}: complete ({len(complete)})" if one else f"{name} {i}: {kinds[i]}"
            )
            if i == 0:  # always chosen first: its partials close the row
                first = mesh
        rng = np.random.default_rng([seed, ci, 0, 1])
        views = depth_views(first, n_partials, rng) if n_partials else []
        row += views
        who = "model 0 " if n_models > 1 else ""
        title += [f"{who}depth view {k} ({len(v)})" for k, v in enumerate(views)]
        if variety == "wide" and LIDAR_VIEWS["train"]:
            lidar = lidar_partial(first, np.random.default_rng([seed, ci, 0, 2]), SIZE_M[name])
            row.append(lidar)
            title.append(f"model 0 LiDAR ({len(lidar)})")
        rows.append(row)
        titles.append(title)
    panel = 2.8 if n_models == 1 else 2.3
    return plot_clouds(rows, titles, path, point_size=0.35, panel_size=panel)
