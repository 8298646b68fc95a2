"""Table I: EMD x10 per category of every model on depth-view partials (test split, view 0).

    python -m experiments.categories [--config cpu] [--models fc,pcn,...]

`--models` defaults to every model of `registry.MODELS`.

The inputs are the back-projected depth views of the test split (one view per model, as
PCN's test set has), scored against the 16384-point ground truth: per-category means, and the
mean of those means. Categories are the table's columns, in the paper's order.
"""

from __future__ import annotations

from tqdm.auto import tqdm

from dpcgjax.data.synthetic import CATEGORIES
from dpcgjax.evaluation import EvalConfig, emd_protocol, evaluate
from experiments import output, registry

# Table I's column order; the paper calls watercraft "vessel".
PAPER_ORDER = ("chair", "car", "cabinet", "airplane", "sofa", "lamp", "table", "watercraft")
COLUMN = {"watercraft": "vessel"}


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("categories", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    models = registry.parse_models(args.models)
    partials, completes, labels = registry.test_items(runs.data_root(), args.per_category)
    results: dict = {}
    firsts: dict = {}
    for model in tqdm(models, desc="models"):
        predict, n_input = registry.predictor(runs, model, train_missing=not args.no_train)
        ecfg = EvalConfig(
            n_input=n_input, eval_points=args.eval_points, batch_size=8, seed=args.seed
        )
        results[model] = evaluate(
            predict, partials, completes, labels, ecfg, progress=True, desc=f"{model} depth"
        )
        firsts[model] = registry.first_per_category(predict, partials, labels, n_input)
    cats = present_categories(results[models[0]])
    table = output.markdown_table(
        ["Category"] + [COLUMN.get(c, c) for c in cats] + ["mean"],
        [
            [registry.LABELS[m]]
            + [results[m]["per_category"][c]["emd_x10"] for c in cats]
            + [results[m]["emd_x10"]]
            for m in models
        ],
    )
    counts = ", ".join(f"{c}: {results[models[0]]['per_category'][c]['n']}" for c in cats)
    notes = [
        f"Test split of the {'embedded synthetic benchmark' if args.data is None else args.data}, "
        f"{len(labels)} shapes "
        f"({counts}); preset `{args.config}`.",
        f"Inputs: depth view 0 of each test model; EMD x10 on random {args.eval_points}-point "
        "subsets of output and ground truth.",
        "Figure: `depth_grid.png` (the first test shape of each category).",
    ]
    output.write_results(
        out,
        "EMD x10 per category on depth partials (paper Table I)",
        {"Table I: EMD x10 per category (depth partials)": table},
        {"categories": cats, "results": results, "emd": emd_protocol(args.eval_points)},
        notes,
        settings=settings,
    )
    _figure(out / "depth_grid.png", partials, completes, labels, firsts, models)
    print((out / "table.md").read_text())
    return results


def present_categories(result: dict) -> list[str]:
    """The categories of an `evaluate` result, in Table I's order."""
    return [c for c in PAPER_ORDER if c in result["per_category"]]


def _figure(path, partials, completes, labels, firsts, models) -> None:
    from dpcgjax.viz import plot_clouds

    idx = sorted(next(iter(firsts.values())))
    rows = [[partials[i]] + [firsts[m][i] for m in models] + [completes[i]] for i in idx]
    titles = [
        [f"depth input ({len(partials[i])})"]
        + [registry.LABELS[m] for m in models]
        + ["ground truth"]
        for i in idx
    ]
    plot_clouds(rows, titles, path, row_labels=[CATEGORIES[int(labels[i])] for i in idx])


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    registry.add_scoring_args(p)
    return p.parse_args(argv)


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
