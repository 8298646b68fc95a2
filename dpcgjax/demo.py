"""`make demo`: complete a few scans of the embedded benchmark with the shipped weights.

The scans are generated here (synthetic shapes and depth views, from seeds outside the training
set), so the demo needs nothing but the repository.
"""

from __future__ import annotations

import pathlib

import numpy as np

from dpcgjax.api import load
from dpcgjax.data.partials import depth_partial
from dpcgjax.data.synthetic import make_model
from dpcgjax.io import write_points
from dpcgjax.losses import chamfer, emd
from dpcgjax.metrics import fscore

DEMO_CATEGORIES = ("airplane", "car", "chair", "table")
DEMO_SEED = 90_000  # far from the build's seeds, so these shapes were never trained on


def demo_scans(categories=DEMO_CATEGORIES, seed: int = DEMO_SEED):
    """(category, partial [K, 3], complete [16384, 3]) for one fresh shape per category."""
    out = []
    for i, cat in enumerate(categories):
        mesh, complete = make_model(cat, [seed, i])
        partial = depth_partial(mesh, np.random.default_rng([seed, i, 1]))
        out.append((cat, partial, complete))
    return out


def _subsets(a: np.ndarray, b: np.ndarray, n: int = 2048, seed: int = 0):
    """Random n-point subsets of both clouds, batched: EMD on them is exact (see losses.emd)."""
    rng = np.random.default_rng(seed)
    return a[None, rng.choice(len(a), n, replace=False)], b[
        None, rng.choice(len(b), n, replace=False)
    ]


def run_demo(
    out_dir: pathlib.Path = pathlib.Path("results/demo"), weights: str = "cpu"
) -> list[dict]:
    from dpcgjax.viz import plot_clouds

    out_dir.mkdir(parents=True, exist_ok=True)
    scans = demo_scans()
    report, outputs = [], {}
    for model in ("ned", "dpcg"):
        completer = load(weights, model=model)
        dense = completer.complete([p for _, p, _ in scans])
        for (cat, partial, complete), d in zip(scans, dense):
            e = float(emd(*_subsets(d, complete))[0])
            cd = float(chamfer(d[None], complete[None], variant="l1")[0])
            f = float(fscore(d[None], complete[None], threshold=0.01)[0])
            report.append(
                {
                    "category": cat,
                    "model": model,
                    "n_partial": len(partial),
                    "emd_x10": 10 * e,
                    "cd_l1_x1e3": 1e3 * cd,
                    "fscore@0.01": f,
                }
            )
            outputs[(cat, model)] = (d, report[-1])
            write_points(out_dir / f"{cat}_{model}.ply", d)
    for cat, partial, _complete in scans:
        write_points(out_dir / f"{cat}_partial.ply", partial)
    # One row per shape: partial, N-DPC, DPCG-Net, ground truth.
    rows = [[p, outputs[(c, "ned")][0], outputs[(c, "dpcg")][0], g] for c, p, g in scans]
    titles = [
        [
            f"{c} partial ({len(p)})",
            f"N-DPC EMDx10 {outputs[(c, 'ned')][1]['emd_x10']:.3f}",
            f"DPCG-Net EMDx10 {outputs[(c, 'dpcg')][1]['emd_x10']:.3f}",
            "ground truth",
        ]
        for c, p, _ in scans
    ]
    fig = plot_clouds(rows, titles, out_dir / "demo.png")
    print(
        f"{'category':<10} {'model':<5} {'partial':>7} {'EMDx10':>8} {'CD-L1x1e3':>10} "
        f"{'F@0.01':>7}"
    )
    for r in report:
        print(
            f"{r['category']:<10} {r['model']:<5} {r['n_partial']:>7} {r['emd_x10']:>8.4f} "
            f"{r['cd_l1_x1e3']:>10.3f} {r['fscore@0.01']:>7.3f}"
        )
    print(
        f"clouds in {out_dir}/, figure {fig} (EMD x10 exact on random 2048-point subsets; CD and "
        "F-score on the full clouds)"
    )
    return report
