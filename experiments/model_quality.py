"""The shipped models' quality on the test split and on the real demo scans.

For each shipped weights file: CD-L1 x1e3, EMD x10 (exact, on random subsets) and F-Score@1 %
of N-DPC and DPCG-Net on the test split's depth partials and at 80 % missing, with the input
itself as a floor to beat; and a figure of the real scans in examples/scans beside
their completions from two viewpoints.

    python -m experiments.model_quality --weights cpu,cpu-long [--per-category N]
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib

import numpy as np

from dpcgjax import metrics
from dpcgjax.data.pcn import CATEGORIES
from dpcgjax.points import resample
from experiments import registry

DEMO = pathlib.Path(__file__).resolve().parents[1] / "examples" / "scans"


def test_inputs(per_category: int | None, ratio: float = 0.8, seed: int = 0):
    """(depth partials, 80 %-masked inputs, completes [M, G, 3], labels [M]) of the test split."""
    from dpcgjax.data.build import ensure_dataset
    from dpcgjax.evaluation import masked_inputs as masked
    from experiments.registry import test_items

    partials, completes, labels = test_items(ensure_dataset(None), per_category)
    return partials, masked(completes, ratio, seed), completes, labels


def shape_scores(
    clouds, completes, eval_points: int | None, seed: int = 0
) -> dict[str, list[float]]:
    """CD-L1 x1e3, EMD x10 (exact, on random `eval_points` subsets; None: no EMD) and
    F-Score@1 % of each cloud against its ground truth, in order."""
    rng = np.random.default_rng(seed)
    rows = {"cd_l1_x1e3": [], "fscore": []}
    pairs = []  # each shape's EMD subsets, drawn in shape order
    for pred, gt in zip(clouds, completes):
        pred, gt = np.asarray(pred, np.float32)[None], np.asarray(gt, np.float32)[None]
        rows["cd_l1_x1e3"].append(float(metrics.cd_l1_x1e3(pred, gt)[0]))
        rows["fscore"].append(float(metrics.fscore(pred, gt)[0]))
        if eval_points is None:
            continue
        sub = lambda a: a[:, rng.choice(a.shape[1], min(eval_points, a.shape[1]), replace=False)]
        p_s, g_s = sub(pred), sub(gt)
        m = min(p_s.shape[1], g_s.shape[1])
        pairs.append((p_s[0, :m], g_s[0, :m]))
    if eval_points is not None:
        rows["emd_x10"] = emd_x10_of(pairs)
    return {k: rows[k] for k in ("cd_l1_x1e3", "emd_x10", "fscore") if k in rows}


def emd_x10_of(pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[float]:
    """EMD x10 of each (pred [m, 3], gt [m, 3]) pair; pairs of one size in one batch, whose
    exact solves share the cores."""
    out: list[float] = [0.0] * len(pairs)
    by_size: dict[int, list[int]] = {}
    for i, (p, _) in enumerate(pairs):
        by_size.setdefault(p.shape[0], []).append(i)
    for idx in by_size.values():
        preds = np.stack([pairs[i][0] for i in idx])
        gts = np.stack([pairs[i][1] for i in idx])
        for i, v in zip(idx, np.asarray(metrics.emd_x10(preds, gts))):
            out[i] = float(v)
    return out


def score(clouds, completes, labels, eval_points: int, seed: int = 0) -> dict:
    """Per-category means, then their mean, of CD-L1 x1e3, EMD x10 and F-Score@1 %, with each
    shape's value (so that two models on the same shapes compare pair by pair)."""
    cats = [CATEGORIES[int(c)] for c in labels]
    out = {}
    for k, v in shape_scores(clouds, completes, eval_points, seed).items():
        per_cat, mean = metrics.per_category_mean(v, cats)
        out[k] = {"mean": mean, "per_category": per_cat, "per_shape": v}
    return out


def paired_difference(a: list[float], b: list[float]) -> tuple[float, float]:
    """Mean of b - a over the same shapes, and its standard error: the noise of a comparison
    of two models on one test set (a difference within about 2 standard errors is a tie)."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    if d.size < 2:
        raise ValueError(f"a paired difference needs at least 2 shapes, got {d.size}")
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))


def paired_lines(table: dict) -> list[str]:
    """Each model's CD-L1 against the first model's, shape by shape: difference and noise."""
    rows = [(n, r["cd_l1_x1e3"]["per_shape"]) for n, r in table.items() if n != "input as it is"]
    if len(rows) < 2:
        return []
    (first, ref), lines = rows[0], []
    for name, values in rows[1:]:
        mean, se = paired_difference(ref, values)
        lines.append(f"- {name} - {first}: CD-L1 x1e3 {mean:+.2f} (standard error {se:.2f})")
    return lines


def figure_columns(completers: dict, keep_input: bool = False) -> dict:
    """name -> a function from a list of scans to their completions: each Completer, and beside
    it the same model with the scan's points kept (`keep_input`) when asked."""
    columns = {}
    for name, completer in completers.items():
        columns[name] = completer.complete
        if keep_input:
            columns[f"{name} + input kept"] = functools.partial(completer.complete, keep_input=True)
    return columns


def real_scans_figure(columns: dict, path: pathlib.Path) -> None:
    """Each demo scan beside each column's completion (`figure_columns`), from the front and
    turned 90 degrees."""
    from dpcgjax.io import read_points
    from dpcgjax.viz import plot_clouds

    scans = sorted(DEMO.glob("*.pcd"))
    clouds = [read_points(p) for p in scans]
    names = list(columns)
    completions = {n: complete(clouds) for n, complete in columns.items()}
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    rows, titles = [], []
    for i, (scan, cloud) in enumerate(zip(scans, clouds)):
        lo, hi = cloud.min(0), cloud.max(0)
        frame = lambda a, lo=lo, hi=hi: (a - (lo + hi) / 2) * (0.8 / (hi - lo).max())
        row, title = [], []
        for view, rot in (("front", np.eye(3)), ("turned 90 deg", turn)):
            row += [frame(cloud) @ rot.T] + [frame(completions[n][i]) @ rot.T for n in names]
            title += [f"{scan.stem} scan ({len(cloud)} pts), {view}"] + [
                f"{n}, {view}" for n in names
            ]
        rows.append(row)
        titles.append(title)
    plot_clouds(rows, titles, path)


def run(args) -> None:
    from dpcgjax.api import load

    names = [n for n in args.weights.split(",") if n]
    models = [m for m in args.models.split(",") if m]
    figure_model = "dpcg" if "dpcg" in models else models[0]  # the real scans' completions
    if args.figure_only:
        completers = {n: load(n, model=figure_model) for n in names}
        columns = figure_columns(completers, args.figure_keep_input)
        real_scans_figure(columns, pathlib.Path(args.figure))
        print(f"wrote {args.figure}")
        return
    # one Completer per (weights, model): each load reads and unpacks the weights file; a
    # missing one is refused before the test split is read
    completers = {(n, m): load(n, model=m) for n in names for m in models}
    partials, masked80, completes, labels = test_inputs(args.per_category)
    results = {"inputs": {}, "n_shapes": len(completes), "eval_points": args.eval_points}
    by_tag = {"depth": partials, "masked80": masked80}
    for tag in (t for t in by_tag if t in args.inputs.split(",")):
        inputs = by_tag[tag]
        results["inputs"][tag] = {}
        if not args.no_floor:
            floor = [resample(x, 16384, np.random.default_rng(0)) for x in inputs]
            results["inputs"][tag]["input as it is"] = score(
                floor, completes, labels, args.eval_points
            )
        for (name, model), completer in completers.items():
            fits = (False, True) if args.fit_scan and model == "dpcg" else (False,)
            for fit in fits:
                outs = completer.complete(list(inputs), keep_input=args.keep_input, fit_scan=fit)
                row = score(outs, completes, labels, args.eval_points)
                label = (
                    f"{name} {model}"
                    + (" + scan fit" if fit else "")
                    + (" + input kept" if args.keep_input else "")
                )
                results["inputs"][tag][label] = row
                print(tag, label, {k: round(v["mean"], 4) for k, v in row.items()})
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    lines = [
        f"# Model quality on the test split ({len(completes)} shapes; EMD x10 exact on "
        f"{args.eval_points}-point subsets; per-category means, then their mean)",
        "",
    ]
    for tag, table in results["inputs"].items():
        lines += [
            f"## {tag}",
            "",
            "| model | CD-L1 x1e3 | EMD x10 | F-Score@1% |",
            "|---|---|---|---|",
        ]
        for name, r in table.items():
            lines.append(
                f"| {name} | {r['cd_l1_x1e3']['mean']:.2f} | {r['emd_x10']['mean']:.3f} | "
                f"{r['fscore']['mean']:.3f} |"
            )
        lines += ["", *paired_lines(table), ""]
    (out / "table.md").write_text("\n".join(lines))
    print(f"wrote {out}/table.md")
    if args.figure:
        chosen = {n: completers[n, figure_model] for n in names}
        real_scans_figure(figure_columns(chosen, args.figure_keep_input), pathlib.Path(args.figure))
        print(f"wrote {args.figure}")


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--weights",
        default="cpu,cpu-long",
        help="comma-separated shipped weights names or .npz paths",
    )
    p.add_argument(
        "--per-category",
        type=registry.loop.positive_int,
        default=None,
        help="test shapes per category (default: all 20)",
    )
    p.add_argument(
        "--eval-points",
        type=registry.loop.positive_int,
        default=2048,
        help="EMD on random subsets of this size",
    )
    p.add_argument(
        "--models", default="ned,dpcg", help="N-DPC (ned) and / or DPCG-Net (dpcg) of each weights"
    )
    p.add_argument(
        "--keep-input",
        action="store_true",
        help="score each model's output with the input's points kept in it (Completer's "
        "keep_input) instead of the network's output alone",
    )
    p.add_argument(
        "--fit-scan",
        action="store_true",
        help="score each DPCG-Net twice: as it is, and keeping the step of G whose completion "
        "lies nearest the scan (Completer's fit_scan; still the network's output alone)",
    )
    p.add_argument("--figure", default="results/real_scans.png", help="'' for none")
    p.add_argument(
        "--figure-keep-input",
        action="store_true",
        help="beside each weights' column of the real-scans figure, one with the scan kept in it",
    )
    p.add_argument("--out", default="results/model_quality")
    p.add_argument(
        "--figure-only", action="store_true", help="draw the real-scans figure, score nothing"
    )
    p.add_argument(
        "--inputs", default="depth,masked80", help="depth views and / or 80 %% masked inputs"
    )
    p.add_argument(
        "--no-floor",
        action="store_true",
        help="skip the input-as-it-is row (its exact EMD against the truth is the slow part)",
    )
    return p.parse_args(argv)


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
