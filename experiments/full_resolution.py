"""N-DPC's and DPCG-Net's rows of Tables I-III, and DPCG-Net's retrained variants of Tables V-VI,
on the paper's metric: EMD of the whole 16384-point clouds, certified.

    python -m experiments.full_resolution [--config cpu] [--models ned,dpcg]
        [--conditions depth,mask80,mask30,mask50,mask60,kitti] [--variants none-d128,...]
        [--per-category 8] [--eval-points 1024] [--out results] [--report-only]

Each condition is one of the tables' inputs: `depth` (Tables I, V, VI), `maskNN` (NN %
missing, Tables II and III; mask80 also V and VI) or `kitti` (Table IV's completion fidelity:
the KITTI-format car scans, `--kitti` or the synthetic set, against their truth). A variant is
one of `experiments.ablation`'s GAN retrains, keyed as its results are (`<feature
loss>-d<chunk>`; the default, l1 with the preset's d, is `dpcg` itself), scored on the
ablation's two inputs, depth and mask80 (default: every variant of the preset; `--variants ""`
for none; missing retrains are trained first). The completions are the tables' own: the same
runs (`registry.predictor`), inputs and resampling as `experiments.categories`,
`masking_sweep`, `kitti_registration` and `ablation`, so each row also holds the table's
subset EMD of that very completion (`sub<eval-points>`) beside the certified full-resolution
bracket (`emd(..., method="certified")`: a feasible dual below, a real matching above; the
upper bound is the value used) and one more seeded 2048-point subset. That makes the rows the
calibration of subset against full EMD as well.

A pair takes tens of seconds on 2 cores, so each row is appended to
OUT/full_resolution/rows/<condition>.jsonl as soon as it is done: an interrupted run, or a
later one, goes on where it stopped, and two processes given different `--conditions`
never write the same file. The baselines are scored on subsets only (their tables' rows).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from dpcgjax import config as C
from dpcgjax.data.synthetic import CATEGORIES
from experiments import output, registry
from experiments.ablation import CONDITIONS as ABLATION_CONDITIONS
from experiments.ablation import (
    LOSS_COLUMN,
    LOSS_NAME,
    check_chunks,
    default_chunks,
    variant_key,
    variants,
)
from experiments.categories import COLUMN, PAPER_ORDER
from experiments.emd_calibration import TABLE_GAP, pair_row, read_rows, summarise

MODELS = ("ned", "dpcg")
KITTI = "kitti"  # Table IV's completion fidelity: each KITTI-format car scan and its truth
CONDITIONS = ("depth", "mask80", "mask30", "mask50", "mask60", KITTI)
VARIANT_CONDITIONS = ABLATION_CONDITIONS  # the ablation's inputs (Tables V and VI)
EXTRA_SUBSET = 2048


def condition_ratio(condition: str) -> float | None:
    """ "depth" or "kitti" -> None (the scans as they are); "mask80" -> 0.8 (the masking test's
    ratio)."""
    if condition in ("depth", KITTI):
        return None
    digits = condition.removeprefix("mask")
    if not condition.startswith("mask") or not digits.isdigit() or not 0 < int(digits) < 100:
        raise ValueError(
            f"--conditions: {condition!r} is neither 'depth', 'kitti' nor 'maskNN' with NN in 1..99"
        )
    return int(digits) / 100


def is_condition(name: str) -> bool:
    try:
        condition_ratio(name)
    except ValueError:
        return False
    return True


def preset_variants(preset: str, losses=None, chunks=None) -> list[str]:
    """The ablation's retrains of `preset` (its feature losses and d; None: the ablation's
    defaults) other than DPCG-Net itself, Table V's first."""
    chunk = C.preset(preset)[1].chunk
    runs = variants(losses or list(LOSS_COLUMN), chunks or default_chunks(chunk), chunk)
    keys = [model_of(loss, d, chunk) for loss, d in runs]
    return [k for k in keys if k != "dpcg"]


def model_of(loss: str, d: int, default_chunk: int) -> str:
    """The rows' model key of the retrain (loss, d): "dpcg" for the default run (L1 with the
    preset's d), else its variant key."""
    return "dpcg" if (loss, d) == ("l1", default_chunk) else variant_key(loss, d)


def run_of(model: str, default_chunk: int) -> tuple[str, int]:
    """`model_of` backwards: "dpcg" -> ("l1", default_chunk), "none-d128" -> ("none", 128)."""
    return ("l1", default_chunk) if model == "dpcg" else parse_variant(model)


def parse_variant(key: str) -> tuple[str, int]:
    """ "none-d128" -> ("none", 128); ValueError names a malformed key."""
    loss, _, d = key.partition("-d")
    if loss not in C.FEATURE_LOSSES or not d.isdigit():
        raise ValueError(
            f"--variants: {key!r} is not <feature loss>-d<chunk> with the loss one of "
            f"{','.join(C.FEATURE_LOSSES)} (e.g. none-d128)"
        )
    return loss, int(d)


def label(model: str) -> str:
    """A row's name: the registry's label, or the variant's one changed field."""
    if model in registry.LABELS:
        return registry.LABELS[model]
    loss, d = parse_variant(model)
    return f"DPCG-Net ({LOSS_NAME[loss]}, d={d})"


def model_predictor(args, runs, model: str):
    """(predict, n_input) of N-DPC, DPCG-Net or a variant (retrained if missing)."""
    if model in MODELS:
        return registry.predictor(runs, model, train_missing=not args.no_train)
    loss, d = parse_variant(model)
    workdir = registry.ensure_gan(runs, loss, d, train_missing=not args.no_train)
    return registry.predictor(runs, "dpcg", train_missing=not args.no_train, gan_dir=workdir)


def fingerprint(pred: np.ndarray) -> list[float]:
    """Per-axis mean and spread of a completion [N, 3]: rows scored on other completions (other
    weights, another seed) are told apart from these without hashing floats bit for bit."""
    return [round(float(v), 5) for v in np.concatenate([pred.mean(0), pred.std(0)])]


def equal_sizes(pred: np.ndarray, gt: np.ndarray, seed: int, item: int):
    """(pred, gt) float32 of one size, as a bijection needs: a subset of the larger cloud,
    seeded by (seed, item), where they differ (never for the presets, whose outputs have the
    truth's 16384 points)."""
    from dpcgjax.evaluation import emd_points, subsample

    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    m = emd_points(None, len(pred), len(gt))
    pick = np.random.default_rng([seed, item])
    return subsample(pred, m, pick), subsample(gt, m, pick)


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
    models = args.models + (args.variants if condition in VARIANT_CONDITIONS else [])
    for model in models:
        done = [r for r in rows if r["model"] == model]
        predict, n_input = model_predictor(args, runs, model)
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
    for model in dict.fromkeys(r["model"] for r in sorted(rows, key=_model_order)):
        mine = [r for r in rows if r["model"] == model]
        out[model] = summarise(mine) | {
            "points": sorted({r["points"] for r in mine}),
            "complete": len(mine) == n_items,
            "full": per_category(mine, "full_upper"),
            "full_lower": per_category(mine, "full_lower"),
            "subset": per_category(mine, f"sub{eval_points}"),
        }
    return out


def _model_order(row: dict) -> tuple[int, int, int]:
    """N-DPC, DPCG-Net, then the variants in Table V's column order, then by d."""
    if row["model"] in MODELS:
        return MODELS.index(row["model"]), 0, 0
    loss, d = parse_variant(row["model"])
    return len(MODELS), list(LOSS_COLUMN).index(loss), d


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
            name = label(model) + ("" if s["complete"] else f" ({s['n']} shapes)")
            for what, key in (("full", "full"), (f"{eval_points} subset", "subset")):
                body.append([f"{name}, {what}"] + [s[key].get(c, "—") for c in cats + ["mean"]])
        md[f"{condition}: EMD x10"] = output.markdown_table(
            ["Model"] + [COLUMN.get(c, c) for c in cats] + ["mean"], body
        )
    body = [
        [
            condition,
            label(model),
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
    test = registry.test_items(runs.data_root(), args.per_category)
    kitti: list = []  # Table IV's pairs, loaded (the synthetic set built) only where needed

    def items(condition: str):
        if condition != KITTI:
            return test
        if not kitti:
            from experiments.kitti_registration import fidelity_items, kitti_root, load_tracklets

            tracklets = load_tracklets(kitti_root(args.kitti))
            if any(t["complete"] is None for t in tracklets):
                raise ValueError(
                    f"--kitti {args.kitti}: the kitti condition needs each tracklet's ground "
                    "truth (complete/tracklet_<k>.pcd), which this folder lacks"
                )
            kitti.extend(fidelity_items(tracklets))
        return kitti

    # every condition with rows is summarised (another process may have scored it), the
    # ones asked for are scored first
    stored = {f.stem for f in (out / "rows").glob("*.jsonl") if is_condition(f.stem)}
    listed = [c for c in CONDITIONS if c in stored or c in args.conditions]
    results = {}
    for condition in listed + sorted((stored | set(args.conditions)) - set(listed)):
        path = out / "rows" / f"{condition}.jsonl"
        if condition in args.conditions and not args.report_only:
            rows = score_condition(args, runs, condition, items(condition), path)
        else:
            rows = read_rows(path)
        if rows:
            results[condition] = summary(rows, len(items(condition)[1]), args.eval_points)
    notes = [
        f"Test split, {len(test[1])} shapes ({args.per_category} per category); preset "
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
    if KITTI in results:
        notes.insert(
            1,
            f"{KITTI}: Table IV's completion fidelity, every car scan of the KITTI-format set "
            f"({args.kitti or 'the synthetic one'}) in its box frame against its tracklet's "
            "truth, completed as `experiments.kitti_registration` does.",
        )
    output.write_results(
        out,
        "N-DPC and DPCG-Net at full resolution (paper Tables I-VI)",
        tables(results, args.eval_points),
        {
            "eval_points": args.eval_points,
            "per_category": args.per_category,
            "seed": args.seed,
            "gap": TABLE_GAP,
            "default_chunk": C.preset(args.config)[1].chunk,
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
        help="comma-separated: depth (Table I), maskNN (NN %% missing, Tables II-III) and / or "
        "kitti (Table IV's fidelity)",
    )
    p.add_argument(
        "--kitti",
        default=None,
        help="kitti condition: a KITTI folder in PCN's layout with complete/ (default: the "
        "synthetic set)",
    )
    p.add_argument(
        "--variants",
        default=None,
        help="comma-separated ablation retrains <loss>-d<chunk> scored on depth and mask80 "
        "(default: every one of the preset's Tables V-VI; '' for none)",
    )
    p.add_argument(
        "--report-only", action="store_true", help="only rewrite the tables from the rows"
    )
    args = p.parse_args(argv)
    if args.variants is None:
        args.variants = preset_variants(args.config)
    else:
        args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    try:
        chunks = [parse_variant(v)[1] for v in args.variants]
        check_chunks(chunks, C.preset(args.config)[0].model.gfv_dim, option="--variants' d")
    except ValueError as e:
        p.error(str(e))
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
