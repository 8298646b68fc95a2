"""Point-cloud figures: a generic grid of 3-D scatters (`plot_clouds`) and the dataset gallery.

Clouds are drawn in the project frame (+y up): matplotlib's vertical axis shows y, and every
panel uses the same camera and the same [-0.5, 0.5]^3 box so panels compare by eye.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import numpy as np

VIEW = {"elev": 25.0, "azim": -55.0}  # one camera for every panel
LIMIT = 0.5  # half-side of the plotted cube; normalised clouds fit inside it


def _as_cloud(points: np.ndarray, where: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(
            f"{where}: expected a point cloud of shape [N, 3], got shape {points.shape}"
        )
    return points


def plot_clouds(
    rows: Sequence[Sequence[np.ndarray | None]],
    titles: Sequence[Sequence[str]] | None,
    path: str | pathlib.Path,
    *,
    point_size: float = 0.4,
    panel_size: float = 2.4,
    limit: float = LIMIT,
    row_labels: Sequence[str] | None = None,
    dpi: int = 110,
) -> pathlib.Path:
    """Save a grid of 3-D scatter plots, `rows[i][j]` a [N, 3] cloud (or None for a blank cell).

    Args:
      rows: R rows of up to C clouds each, [N, 3] in the +y-up frame.
      titles: the same nesting as `rows` (a title per panel), or None.
      path: output image; the parent folder is created.
      point_size: matplotlib marker size.
      panel_size: inches per panel.
      limit: axes span [-limit, limit] on every axis.
      row_labels: optional text at the left of each row.
      dpi: resolution of the saved image.

    Returns:
      The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("plot_clouds: `rows` is empty; expected a list of rows of [N, 3] clouds")
    if titles is not None and (
        len(titles) != len(rows) or any(len(t) != len(r) for t, r in zip(titles, rows))
    ):
        raise ValueError(
            "plot_clouds: `titles` must have the same nesting as `rows` (one title per cloud)"
        )
    if row_labels is not None and len(row_labels) != len(rows):
        raise ValueError(f"plot_clouds: {len(row_labels)} row_labels for {len(rows)} rows")
    n_cols = max(len(r) for r in rows)
    fig = plt.figure(figsize=(panel_size * n_cols, panel_size * len(rows)))
    for i, row in enumerate(rows):
        for j, cloud in enumerate(row):
            if cloud is None:
                continue
            pts = _as_cloud(cloud, f"rows[{i}][{j}]")
            ax = fig.add_subplot(len(rows), n_cols, i * n_cols + j + 1, projection="3d")
            # matplotlib's vertical axis is its third one: plot (x, z, y) so +y is up.
            # sparse clouds (partials) get larger markers so every panel reads at a glance
            size = point_size * float(np.clip(np.sqrt(16384 / max(len(pts), 1)), 1.0, 6.0))
            ax.scatter(
                pts[:, 0],
                pts[:, 2],
                pts[:, 1],
                s=size,
                c=pts[:, 1],
                cmap="viridis",
                vmin=-limit,
                vmax=1.6 * limit,
                linewidths=0,
                depthshade=False,
            )
            ax.set(xlim=(-limit, limit), ylim=(limit, -limit), zlim=(-limit, limit))
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(**VIEW)
            ax.set_axis_off()
            if titles is not None and titles[i][j]:
                ax.set_title(titles[i][j], fontsize=8)
            if row_labels is not None and j == 0:
                ax.text2D(
                    -0.05,
                    0.5,
                    row_labels[i],
                    transform=ax.transAxes,
                    rotation=90,
                    va="center",
                    fontsize=9,
                )
    # margins in inches, so a single row keeps room for its titles
    height = panel_size * len(rows)
    fig.subplots_adjust(
        left=0.02, right=0.98, bottom=0.05 / height, top=1 - 0.3 / height, wspace=0.0, hspace=0.08
    )
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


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
    from dpcgjax.data.build import LIDAR_VIEWS
    from dpcgjax.data.kitti import lidar_partial
    from dpcgjax.data.partials import depth_views
    from dpcgjax.data.synthetic import CATEGORIES, SIZE_M, make_model, sample_params, subtype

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
