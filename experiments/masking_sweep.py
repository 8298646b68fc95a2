"""Tables II and III, Fig. 5: EMD x10 (and CD) of every model at 30/50/60/80 % missing.

    python -m experiments.masking_sweep [--config cpu] [--models fc,pcn,...]

`--models` defaults to every model of `registry.MODELS`.

Masked inputs: a random point of the 16384-point ground truth and the ratio x 16384 points
nearest it are removed (paper IV-B); `--method viewpoint` crops nearest a random viewpoint
instead (PF-Net/PoinTr). Scored on the test split, per-category means then their mean.
"""

from __future__ import annotations

from tqdm.auto import tqdm

from dpcgjax.data.synthetic import CATEGORIES
from dpcgjax.evaluation import EvalConfig, emd_protocol, evaluate, masked_inputs
from experiments import output, registry


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("masking_sweep", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    models = registry.parse_models(args.models)
    ratios = registry.parse_ratios(args.ratios)
    _, completes, labels = registry.test_items(runs.data_root(), args.per_category)
    inputs = {r: masked_inputs(completes, r, seed=args.seed, method=args.method) for r in ratios}
    results: dict = {}
    figure_rows: dict = {}
    for model in tqdm(models, desc="models"):
        predict, n_input = registry.predictor(runs, model, train_missing=not args.no_train)
        ecfg = EvalConfig(
            n_input=n_input, eval_points=args.eval_points, batch_size=8, seed=args.seed
        )
        results[model] = {}
        for r in ratios:
            results[model][str(r)] = evaluate(
                predict,
                inputs[r],
                completes,
                labels,
                ecfg,
                progress=True,
                desc=f"{model} {int(r * 100)}%",
            )
        figure_rows[model] = registry.first_per_category(
            predict, inputs[max(ratios)], labels, n_input
        )
    tables = _tables(results, models, ratios)
    notes = [
        f"Test split of the {'embedded synthetic benchmark' if args.data is None else args.data}, "
        f"{len(labels)} shapes; preset `{args.config}`.",
        f"EMD x10 on random {args.eval_points}-point subsets of output and ground truth; CD = "
        "paper eq. 8 x1e3 on the full clouds.",
        f"Masking: {args.method}, seed {args.seed}.",
    ]
    output.write_results(
        out,
        "Masking test (paper Tables II and III)",
        tables,
        {"ratios": ratios, "results": results, "emd": emd_protocol(args.eval_points)},
        notes,
        settings=settings,
    )
    _figure(
        out / "fig5_grid.png",
        inputs[max(ratios)],
        completes,
        labels,
        figure_rows,
        models,
        max(ratios),
    )
    print((out / "table.md").read_text())
    return results


def _tables(results, models, ratios) -> dict:
    label = registry.LABELS
    t2 = output.markdown_table(
        ["Missing"] + [f"{int(r * 100)}%" for r in ratios],
        [[label[m]] + [results[m][str(r)]["emd_x10"] for r in ratios] for m in models],
    )
    cd = output.markdown_table(
        ["Missing (CD x1e3)"] + [f"{int(r * 100)}%" for r in ratios],
        [[label[m]] + [results[m][str(r)]["cd_paper_x1e3"] for r in ratios] for m in models],
    )
    top = str(max(ratios))
    cats = [c for c in CATEGORIES if c in results[models[0]][top]["per_category"]]
    t3 = output.markdown_table(
        ["Category"] + cats + ["mean"],
        [
            [label[m]]
            + [results[m][top]["per_category"][c]["emd_x10"] for c in cats]
            + [results[m][top]["emd_x10"]]
            for m in models
        ],
    )
    return {
        "Table II: EMD x10 by missing ratio": t2,
        "CD (paper eq. 8) x1e3 by missing ratio": cd,
        f"Table III: EMD x10 per category at {int(float(top) * 100)}% missing": t3,
    }


def _figure(path, partials, completes, labels, rows_by_model, models, ratio):
    from dpcgjax.viz import plot_clouds

    idx = sorted(next(iter(rows_by_model.values())))
    rows = [[partials[i]] + [rows_by_model[m][i] for m in models] + [completes[i]] for i in idx]
    titles = [
        [f"input ({int(ratio * 100)}% missing)"]
        + [registry.LABELS[m] for m in models]
        + ["ground truth"]
        for _ in idx
    ]
    plot_clouds(rows, titles, path, row_labels=[CATEGORIES[int(labels[i])] for i in idx])


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    registry.add_masking_args(p)
    registry.add_scoring_args(p)
    args = p.parse_args(argv)
    registry.parse_models(args.models)  # fail before training, not after
    registry.parse_ratios(args.ratios)
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
