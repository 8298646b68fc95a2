"""Tables I-III's N-DPC and DPCG-Net rows on the paper's metric: EMD of the whole 16384-point
clouds, certified (issue 12).

    python -m experiments.full_resolution [--config cpu] [--models ned,dpcg]
        [--conditions depth,mask80,mask30,mask50,mask60] [--per-category 8]
        [--eval-points 1024] [--out results] [--report-only]

Each condition is one of the tables' inputs: `depth` (Table I) or `maskNN` (NN % missing,
Tables II and III). The completions are the tables' own: the same runs (`registry.predictor`),
inputs and resampling as `experiments.categories` and `experiments.masking_sweep`, so each row
also holds the table's subset EMD of that very completion (`sub<eval-points>`) beside the
certified full-resolution bracket (`emd(..., method="certified")`: a feasible dual below, a
real matching above; the upper bound is the value used) and one more seeded 2048-point subset.
That makes the rows the calibration of subset against full EMD as well.

A pair takes tens of seconds on 2 cores, so each row is appended to
OUT/full_resolution/rows/<condition>.jsonl as soon as it is done: an interrupted run, or a
later sitting, goes on where it stopped, and two processes given different `--conditions`
never write the same file. The baselines are scored on subsets only (their tables' rows).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from dpcgjax.data.synthetic import CATEGORIES
from experiments import output, registry
from experiments.categories import COLUMN, PAPER_ORDER
from experiments.emd_calibration import TABLE_GAP, pair_row, read_rows, summarise

MODELS = ("ned", "dpcg")
CONDITIONS = ("depth", "mask80", "mask30", "mask50", "mask60")
EXTRA_SUBSET = 2048


def condition_ratio(condition: str) -> float | None:
    """ "depth" -> None (Table I's depth views); "mask80" -> 0.8 (the masking test's ratio)."""
    if condition == "depth":
        return None
    digits = condition.removeprefix("mask")
    if not condition.startswith("mask") or not digits.isdigit() or not 0 < int(digits) < 100:
        raise ValueError(
            f"--conditions: {condition!r} is neither 'depth' nor 'maskNN' with NN in 1..99"
        )
    return int(digits) / 100


def is_condition(name: str) -> bool:
    try:
        condition_ratio(name)
    except ValueError:
        return False
    return True


def fingerprint(pred: np.ndarray) -> list[float]:
    """Per-axis mean and spread of a completion [N, 3]: rows scored on other completions (other
    weights, another seed) are told apart from these without hashing floats bit for bit."""
    return [round(float(v), 5) for v in np.concatenate([pred.mean(0), pred.std(0)])]


def equal_sizes(pred: np.ndarray, gt: np.ndarray, seed: int, item: int):
    """(pred, gt) float32 of one size, as a bijection needs: a subset of the larger cloud,
    seeded by (seed, item), where they differ (never for the presets, whose outputs have the
    truth's 16384 points)."""
    from dpcgjax.evaluation import _subsample, emd_points

    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    m = emd_points(None, len(pred), len(gt))
    pick = np.random.default_rng([seed, item])
    return _subsample(pred, m, pick), _subsample(gt, m, pick)


def check_rows(rows: list[dict], dense: np.ndarray, where: pathlib.Path) -> None:
    """SystemExit when a stored row's completion is not the one made now."""
    for r in rows:
        if not np.allclose(r["fingerprint"], fingerprint(dense[r["item"]]), atol=2e-4):
            raise SystemExit(
                f"{where}: item {r['item']} of {r['model']} was scored on another completion "
                "(other weights or seed); use another --out"
            )


def score_condition(args, runs, condition: str, data, path: pathlib.Path) -> list[dict]:
    """Scores the (model, item) pairs of one condition not yet in `path`, appending each row as
    it is done -> every row of the condition."""
    from tqdm.auto import tqdm

    from dpcgjax.evaluation import EvalConfig, complete_items, masked_inputs, score_items

    partials, completes, labels = data
    ratio = condition_ratio(condition)
    inputs = partials if ratio is None else masked_inputs(completes, ratio, seed=args.seed)
    rows = read_rows(path)
    for model in args.models:
        done = [r for r in rows if r["model"] == model]
        predict, n_input = registry.predictor(runs, model, train_missing=not args.no_train)
        ecfg = EvalConfig(
            n_input=n_input, eval_points=args.eval_points, batch_size=8, seed=args.seed
        )
        dense, rng = complete_items(predict, inputs, ecfg, desc=f"{model} {condition}")
        check_rows(done, dense, path)
        subset = score_items(dense, completes, ecfg, rng)["emd_x10"]
        todo = sorted(set(range(len(completes))) - {r["item"] for r in done})
        for i in tqdm(todo, desc=f"{model} {condition} pairs"):
            row = {
                "condition": condition,
                "model": model,
                "item": i,
                "category": CATEGORIES[int(labels[i])],
                "fingerprint": fingerprint(dense[i]),
                f"sub{args.eval_points}": float(subset[i]),
            }
            pred, gt = equal_sizes(dense[i], completes[i], args.seed, i)
            row["points"] = len(gt)
            row.update(pair_row(pred, gt, seed=args.seed + i, subsets=(EXTRA_SUBSET,)))
            with path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            rows.append(row)
    return rows


def per_category(rows: list[dict], key: str) -> dict[str, float]:
    """{category: mean of `key`} in Table I's column order, plus "mean": the mean of those
    (the tables' protocol)."""
    cats = [c for c in PAPER_ORDER if any(r["category"] == c for r in rows)]
    out = {c: float(np.mean([r[key] for r in rows if r["category"] == c])) for c in cats}
    return out | {"mean": float(np.mean(list(out.values())))}


def summary(rows: list[dict], n_items: int, eval_points: int) -> dict:
    """Per model: the calibration figures (`emd_calibration.summarise`), the per-category means
    of the full-resolution value and of the table's subset, and whether every item is in."""
    out = {}
    for model in MODELS:
        mine = [r for r in rows if r["model"] == model]
        if not mine:
            continue
        out[model] = summarise(mine) | {
            "points": sorted({r["points"] for r in mine}),
            "complete": len(mine) == n_items,
            "full": per_category(mine, "full_upper"),
            "full_lower": per_category(mine, "full_lower"),
            "subset": per_category(mine, f"sub{eval_points}"),
        }
    return out


def tables(results: dict, eval_points: int) -> dict[str, str]:
    """The markdown tables: per condition, full-resolution and subset means per category."""
    md = {}
    for condition, by_model in results.items():
        if not by_model:
            continue
        # a condition still being scored may cover fewer categories for one model
        cats = [c for c in PAPER_ORDER if any(c in s["full"] for s in by_model.values())]
        body = []
        for model, s in by_model.items():
            label = registry.LABELS[model] + ("" if s["complete"] else f" ({s['n']} shapes)")
            for name, key in (("full", "full"), (f"{eval_points} subset", "subset")):
                body.append([f"{label}, {name}"] + [s[key].get(c, "—") for c in cats + ["mean"]])
        md[f"{condition}: EMD x10"] = output.markdown_table(
            ["Model"] + [COLUMN.get(c, c) for c in cats] + ["mean"], body
        )
    body = [
        [
            condition,
            registry.LABELS[model],
            s["n"],
            f"{100 * s['bracket_max']:.2f} %",
            s["full_upper"],
            s[f"sub{eval_points}"],
            f"{s[f'ratio{eval_points}']:.3f}",
            f"{s[f'spearman{eval_points}']:.3f}" if s[f"spearman{eval_points}"] else "",
            s[f"sub{EXTRA_SUBSET}"],
            f"{s[f'ratio{EXTRA_SUBSET}']:.3f}",
            f"{s['cpu_seconds_median']:.0f}",
        ]
        for condition, by_model in results.items()
        for model, s in by_model.items()
    ]
    md["Calibration: subset against full resolution"] = output.markdown_table(
        [
            "Inputs",
            "Model",
            "Shapes",
            "Worst bracket",
            "Full",
            f"{eval_points} subset",
            "Ratio",
            "Spearman",
            f"{EXTRA_SUBSET} subset",
            "Ratio",
            "CPU s / pair",
        ],
        body,
        floatfmt=".4f",
    )
    return md


def run(args) -> dict:
    runs = registry.runs_from(args)
    out = output.out_dir("full_resolution", args.out)
    (out / "rows").mkdir(exist_ok=True)
    data = registry.test_items(runs.data_root(), args.per_category)
    # every condition with rows is summarised (another process may have scored it), the
    # ones asked for are scored first
    stored = {f.stem for f in (out / "rows").glob("*.jsonl") if is_condition(f.stem)}
    listed = [c for c in CONDITIONS if c in stored or c in args.conditions]
    results = {}
    for condition in listed + sorted((stored | set(args.conditions)) - set(listed)):
        path = out / "rows" / f"{condition}.jsonl"
        if condition in args.conditions and not args.report_only:
            rows = score_condition(args, runs, condition, data, path)
        else:
            rows = read_rows(path)
        if rows:
            results[condition] = summary(rows, len(data[1]), args.eval_points)
    notes = [
        f"Test split, {len(data[1])} shapes ({args.per_category} per category); preset "
        f"`{args.config}`; the tables' completions (same runs, inputs and seed {args.seed}).",
        'Full: the certified EMD of the whole clouds (`emd(..., method="certified")`, gap '
        f"{TABLE_GAP}): the mean of each pair's upper bound, the cost of a real matching; "
        "the worst bracket is the largest (upper - lower) / upper over the pairs.",
        f"Subset: exact EMD (scipy LSA) on the tables' own random {args.eval_points}-point "
        f"subsets; {EXTRA_SUBSET} subset: one more seeded draw per pair. Ratio: subset mean "
        "over full mean (the per-category means' mean for the tables above, the plain mean "
        "over shapes in the calibration). Spearman: rank correlation of subset and full values "
        "across shapes.",
    ]
    output.write_results(
        out,
        "N-DPC and DPCG-Net at full resolution (paper Tables I-III)",
        tables(results, args.eval_points),
        {
            "eval_points": args.eval_points,
            "per_category": args.per_category,
            "seed": args.seed,
            "gap": TABLE_GAP,
            "conditions": results,
        },
        notes,
    )
    print((out / "table.md").read_text())
    return results


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    p.set_defaults(models=",".join(MODELS), per_category=8)
    registry.add_scoring_args(p)
    p.set_defaults(eval_points=1024)
    p.add_argument(
        "--conditions",
        default=",".join(CONDITIONS),
        help="comma-separated: depth (Table I) and / or maskNN (NN %% missing, Tables II-III)",
    )
    p.add_argument(
        "--report-only", action="store_true", help="only rewrite the tables from the rows"
    )
    args = p.parse_args(argv)
    args.models = registry.parse_models(args.models)
    if bad := [m for m in args.models if m not in MODELS]:
        p.error(f"--models takes ned and / or dpcg (the baselines stay on subsets), got {bad}")
    args.conditions = [c for c in args.conditions.split(",") if c]
    try:
        [condition_ratio(c) for c in args.conditions]
    except ValueError as e:
        p.error(str(e))
    if args.per_category is not None and args.per_category < 1:
        p.error(f"--per-category must be >= 1, got {args.per_category}")
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
