"""Table VII, Fig. 8: PointNet accuracy on masked partial inputs and on their completions.

    python -m experiments.classification [--config cpu] [--models fc,pcn,...]

`--models` defaults to every model of `registry.MODELS`.

The classifier (paper IV-E: shared MLP [64, 128, 256, 1024], max-pool, FC [512, 256, 8]) is
trained on the complete clouds of the train split (`dpcgjax.train.classifier`, the preset of
the same name as `--config`, in `<runs>/classifier-<preset>`; a finished run is reloaded).
It then classifies the masked inputs of the test split at 30/50/60/80 % missing and every
model's completions of them. Fig. 8 is the confusion matrix of DPCG-Net's completions at the
largest ratio.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
from tqdm.auto import tqdm

from dpcgjax.data.pcn import CATEGORIES
from dpcgjax.evaluation import masked_inputs
from dpcgjax.train import classifier as clf
from dpcgjax.train import loop, trainer
from experiments import output, registry


def classifier_for(
    runs: registry.Runs, name: str, steps: int | None = None, train_missing: bool = True
):
    """(params, ClassifierConfig, training metrics) of `<runs>/classifier-<name>[-s<steps>]`,
    trained on the train split's complete clouds unless that run is finished."""
    cfg = clf.preset(name)
    if steps:
        cfg = dataclasses.replace(cfg, steps=steps)
    workdir = runs.root / (
        f"classifier-{name}"
        if steps in (None, clf.preset(name).steps)
        else f"classifier-{name}-s{steps}"
    )
    if not train_missing and not trainer.finished(workdir):
        raise FileNotFoundError(
            f"no finished classifier run in {workdir}; train it with "
            f"`python -m dpcgjax.train.classifier --config {name} --workdir {workdir}`"
        )
    params, metrics = clf.train_classifier(cfg, runs.data_root(), workdir)
    return params, cfg, dict(metrics, workdir=str(workdir))


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("classification", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    models = registry.parse_models(args.models)
    ratios = registry.parse_ratios(args.ratios)
    params, ccfg, train_metrics = classifier_for(
        runs, args.classifier or args.config, args.classifier_steps, not args.no_train
    )
    _, completes, labels = registry.test_items(runs.data_root(), args.per_category)
    inputs = {r: masked_inputs(completes, r, seed=args.seed, method=args.method) for r in ratios}

    def classify(clouds):
        return clf.predict_labels(
            params, clouds, n_points=ccfg.n_points, batch_size=ccfg.batch_size, seed=args.seed
        )

    predicted = {
        "ground_truth": {"-": classify(completes)},
        "input": {str(r): classify(inputs[r]) for r in ratios},
    }
    for model in tqdm(models, desc="models"):
        predict, n_input = registry.predictor(runs, model, train_missing=not args.no_train)
        predicted[model] = {}
        for r in tqdm(ratios, desc=model, leave=False):
            dense = registry.complete_all(predict, inputs[r], n_input, seed=args.seed)
            predicted[model][str(r)] = classify(dense)
    accuracy = {
        row: {k: float(np.mean(p == labels)) for k, p in by_ratio.items()}
        for row, by_ratio in predicted.items()
    }
    rows = [["Input"] + [100 * accuracy["input"][str(r)] for r in ratios]]
    rows += [[registry.LABELS[m]] + [100 * accuracy[m][str(r)] for r in ratios] for m in models]
    table = output.markdown_table(
        ["Missing"] + [f"{int(r * 100)}%" for r in ratios], rows, floatfmt=".2f"
    )
    top = str(max(ratios))
    cm_model = "dpcg" if "dpcg" in models else models[-1]
    cm = clf.confusion_matrix(labels, predicted[cm_model][top], ccfg.n_classes)
    fig = out / "fig8_confusion.png"
    confusion_figure(fig, cm, f"{registry.LABELS[cm_model]}, {int(float(top) * 100)}% missing")
    notes = [
        "Accuracy (%) on the test split of the "
        f"{'embedded synthetic benchmark' if args.data is None else args.data}, "
        f"{len(labels)} shapes; preset `{args.config}`.",
        f"Classifier `{ccfg.name}` ({ccfg.steps} steps, {ccfg.n_points} points per cloud) in "
        f"`{train_metrics['workdir']}`; "
        f"accuracy on the complete test clouds {100 * accuracy['ground_truth']['-']:.2f}%.",
        f"Masking: {args.method}, seed {args.seed}; every cloud is resampled to {ccfg.n_points} "
        "points before the classifier.",
        f"Figure: `{fig.name}` (rows: true class, columns: predicted; row percentages).",
    ]
    data = {
        "ratios": ratios,
        "accuracy": accuracy,
        "confusion": {"model": cm_model, "ratio": float(top), "matrix": cm.tolist()},
        "classifier": {k: v for k, v in train_metrics.items() if k != "reloaded"},
    }
    output.write_results(
        out,
        "Classification of partial and completed clouds (paper Table VII, Fig. 8)",
        {"Table VII: classification accuracy (%)": table},
        data,
        notes,
        settings=settings,
    )
    print((out / "table.md").read_text())
    return data


def confusion_figure(path: pathlib.Path, matrix: np.ndarray, title: str) -> pathlib.Path:
    """Fig. 8: the row-normalised confusion matrix (%), over the classes that occur."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matrix = np.asarray(matrix)
    used = np.flatnonzero(matrix.sum(0) + matrix.sum(1))
    m = matrix[np.ix_(used, used)].astype(float)
    pct = 100 * m / np.maximum(m.sum(1, keepdims=True), 1)
    names = ["vessel" if CATEGORIES[i] == "watercraft" else CATEGORIES[i] for i in used]
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(used), 0.8 + 0.7 * len(used)))
    im = ax.imshow(pct, cmap="Blues", vmin=0, vmax=100)
    for i in range(len(used)):
        for j in range(len(used)):
            ax.text(
                j,
                i,
                f"{pct[i, j]:.0f}%",
                ha="center",
                va="center",
                fontsize=8,
                color="white" if pct[i, j] > 60 else "black",
            )
    ax.set_xticks(range(len(used)), names, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(used)), names, fontsize=8)
    ax.set(xlabel="predicted", ylabel="true", title=title)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="% of the true class")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    registry.add_masking_args(p)
    p.add_argument(
        "--classifier",
        default=None,
        choices=sorted(clf.PRESETS),
        help="classifier preset (default: the one named like --config)",
    )
    p.add_argument(
        "--classifier-steps",
        type=loop.positive_int,
        default=None,
        help="override the classifier's training steps",
    )
    registry.add_scoring_args(p, eval_points=False)
    args = p.parse_args(argv)
    registry.parse_ratios(args.ratios)  # fail before training, not after
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
