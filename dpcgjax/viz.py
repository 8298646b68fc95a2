"""Point-cloud figures: a generic grid of 3-D scatters (`plot_clouds`); the dataset gallery
(`dpcgjax.data.gallery`) is drawn with it.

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
