"""The fit gap and the retrieval floor: a completion network against a lookup in its training set.

For each test partial (depth view 0, and the 80 %-masked input of `model_quality`):

- the model's completion (default: the shipped DPCG-Net `cpu-fast`, the default weights);
- retrieval: the training shape of the same category that lies nearest to the partial, by the
  mean one-sided distance from the partial's points to the shape's points (a cKDTree per
  shape), its 16384 points scored as a completion;
- an oracle: of the k nearest shapes by that distance, the one whose CD-L1 against the truth
  is smallest (it knows the truth: a bound on what retrieval of k candidates can reach);
- a reference for G: the encoder-decoder given the complete truth itself (`--model ned` on
  it), which is what DPCG-Net decodes when G(x) reaches its training target E(truth); a
  completion nearer than this needs a better decoder, or a G that finds a better feature than
  its target;

and the model on the training split's depth views (view 0), the fit gap. With `--keep-input`
every row, retrieval's and the oracle's too, has the scan's own points kept in it
(`completion.keep_observed`), so that the comparison stays like for like. Every row gives CD-L1
x1e3, F-Score@1 % and EMD x10 (exact, on 2048-point subsets; `model_quality.shape_scores`),
per-category means then their mean, with the standard error over the shapes; the test rows
also give their CD-L1 difference to the model with the standard error of that paired
difference, so a difference smaller than about twice it is noise.

    python -m experiments.fit_gap [--weights cpu-fast] [--model dpcg] [--per-category N]
        [--fit-scan] [--keep-input]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from dpcgjax import metrics
from dpcgjax.completion import keep_observed
from dpcgjax.data.pcn import CATEGORIES
from experiments import registry
from experiments.model_quality import shape_scores
from experiments.output import markdown_table, out_dir, write_results

SCORES = ("cd_l1_x1e3", "fscore", "emd_x10")
HEADERS = {"cd_l1_x1e3": "CD-L1 x1e3", "fscore": "F-Score@1%", "emd_x10": "EMD x10"}
INPUTS = ("depth", "masked80")


def nearest_shapes(
    partials: Sequence[np.ndarray],
    labels: Sequence[int],
    shapes: np.ndarray,
    shape_labels: Sequence[int],
    k: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The k shapes of each partial's category nearest to it, nearest first.

    The distance from a partial P to a shape S is mean_{p in P} min_{s in S} |p - s|: one-sided,
    so a shape that covers the partial and goes on where the partial stops is near.

    Args:
      partials: M clouds [K_i, 3].
      labels: [M] category of each partial.
      shapes: [T, G, 3] the candidate shapes (the training split's ground truths).
      shape_labels: [T] category of each shape.
      k: how many to return; at most the fewest shapes of a partial's category.

    Returns:
      (indices into `shapes` [M, k], their distances [M, k]), by increasing distance.
    """
    labels, shape_labels = np.asarray(labels), np.asarray(shape_labels)
    idx = np.zeros((len(partials), k), np.int64)
    dist = np.zeros((len(partials), k))
    for c in np.unique(labels):
        pool = np.flatnonzero(shape_labels == c)
        if len(pool) < k:
            raise ValueError(
                f"category {CATEGORIES[int(c)]!r} has {len(pool)} training shapes, fewer than k={k}"
            )
        trees = [cKDTree(np.asarray(shapes[j], np.float64)) for j in pool]  # one category's
        for i in np.flatnonzero(labels == c):
            p = np.asarray(partials[i], np.float64)
            d = np.array([t.query(p)[0].mean() for t in trees])
            order = np.argsort(d, kind="stable")[:k]
            idx[i], dist[i] = pool[order], d[order]
    return idx, dist


def oracle_pick(candidates: np.ndarray, shapes: np.ndarray, completes: np.ndarray) -> np.ndarray:
    """[M] the candidate (a row of `candidates` [M, k], indices into `shapes`) with the lowest
    CD-L1 against each truth `completes[i]`."""
    picks = np.zeros(len(candidates), np.int64)
    for i, cand in enumerate(candidates):
        truth = np.broadcast_to(
            np.asarray(completes[i], np.float32), (len(cand),) + completes[i].shape
        )
        cd = np.asarray(metrics.cd_l1_x1e3(np.asarray(shapes[cand], np.float32), truth))
        picks[i] = cand[int(np.argmin(cd))]
    return picks


def category_mean_se(values: Sequence[float], labels: Sequence[int]) -> tuple[float, float | None]:
    """(mean of the per-category means, its standard error sqrt(sum_c var_c / n_c) / C with
    each category's sample variance; None when a category has a single shape)."""
    values, labels = np.asarray(values, np.float64), np.asarray(labels)
    means, var = [], 0.0
    cats = np.unique(labels)
    for c in cats:
        v = values[labels == c]
        means.append(v.mean())
        var = None if var is None or len(v) < 2 else var + v.var(ddof=1) / len(v)
    return float(np.mean(means)), None if var is None else float(np.sqrt(var) / len(cats))


def emd_items(labels: Sequence[int], per_category: int | None) -> np.ndarray:
    """Indices of the shapes whose EMD is scored: the first `per_category` of each category, in
    order (None: all)."""
    labels = np.asarray(labels)
    if per_category is None:
        return np.arange(len(labels))
    return np.sort(
        np.concatenate([np.flatnonzero(labels == c)[:per_category] for c in np.unique(labels)])
    )


def summarise(
    per_shape: dict[str, list[float]],
    labels,
    emd_idx: np.ndarray,
    reference: dict | None = None,
) -> dict:
    """{score: {mean, se, per_category, per_shape}} of one row, EMD x10 over the shapes
    `emd_idx` and the others over all; with `reference` (another row's per-shape scores on the
    same shapes) also `vs_model`: {score: {diff, se}} of the paired per-shape differences."""
    labels = np.asarray(labels)
    row: dict = {}
    for name in SCORES:
        lab = labels[emd_idx] if name == "emd_x10" else labels
        mean, se = category_mean_se(per_shape[name], lab)
        per_cat, _ = metrics.per_category_mean(per_shape[name], [CATEGORIES[int(c)] for c in lab])
        row[name] = {"mean": mean, "se": se, "per_category": per_cat, "per_shape": per_shape[name]}
        if reference is not None:
            d = np.asarray(per_shape[name]) - np.asarray(reference[name])
            diff, se = category_mean_se(d, lab)
            row.setdefault("vs_model", {})[name] = {"diff": diff, "se": se}
    return row


def split_items(root, split: str, per_category: int | None):
    """(depth partials (view 0), completes [M, G, 3], labels [M]) of a split, `per_category`
    shapes of each category (stratified, as validation picks them) or all."""
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.train.ed import validation_items

    packed = load_packed(root, split)
    n = None if per_category is None else per_category * len(set(packed.labels.tolist()))
    return validation_items(packed, n)


def fit_gap(
    complete: Callable[[list[np.ndarray]], list[np.ndarray]],
    test: dict[str, tuple],
    train_items: tuple,
    bank: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    k: int = 10,
    eval_points: int = 2048,
    emd_per_category: int | None = None,
    keep_input: bool = False,
    reproduce: Callable[[list[np.ndarray]], list[np.ndarray]] | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Scores the model, retrieval and the best-of-k oracle on each test input, and the model
    on the training split.

    Args:
      complete: a list of clouds -> their completions (`Completer.complete`).
      test: input name -> (inputs [K_i, 3] each, completes [M, G, 3], labels [M]).
      train_items: (depth partials, completes, labels) of the training shapes the model is
        scored on.
      bank: (shapes [T, G, 3], labels [T], model ids [T]) that retrieval looks in.
      k: the oracle's candidates.
      eval_points: EMD subset size.
      emd_per_category: EMD on this many shapes of each category (`emd_items`; None: all);
        CD-L1 and F-Score on all.
      keep_input: keep each scan's points in the retrieved and the oracle's shape
        (`keep_observed`, as `Completer.complete(keep_input=True)` does; `complete` is then
        expected to keep them too).
      reproduce: a list of complete clouds -> the encoder-decoder's outputs from them (the
        ceiling row; None: no such row).
      log: where progress lines go.

    Returns:
      {"inputs": {name: {"model": row, "retrieval": row, "oracle": row[, "ceiling": row]}},
      "train": row,
      "picks": {name: {"retrieval": [model ids], "oracle": [model ids], "distance": [M]}}}
      with rows as `summarise` writes them.
    """
    shapes, shape_labels, shape_ids = bank

    def row(what: str, clouds, truths, labels, reference=None) -> dict:
        t = time.time()
        per_shape = shape_scores(clouds, truths, None)
        sub = emd_items(labels, emd_per_category)
        emd = shape_scores([clouds[i] for i in sub], truths[sub], eval_points)["emd_x10"]
        out = summarise({**per_shape, "emd_x10": emd}, labels, sub, reference)
        log(f"{what}: CD-L1 x1e3 {out['cd_l1_x1e3']['mean']:.2f} ({time.time() - t:.0f} s)")
        return out

    def kept(clouds, inputs):
        if not keep_input:
            return clouds
        return [keep_observed(c, x, np.random.default_rng(0)) for c, x in zip(clouds, inputs)]

    results: dict = {"inputs": {}, "picks": {}}
    reproduced: dict[int, list[np.ndarray]] = {}  # one decode of each truth set, whatever input
    for name, (inputs, truths, labels) in test.items():
        model = row(f"{name} model", complete(list(inputs)), truths, labels)
        ref = {s: model[s]["per_shape"] for s in SCORES}
        near, dist = nearest_shapes(inputs, labels, shapes, shape_labels, k)
        best = oracle_pick(near, shapes, truths)
        retrieved, picked = kept(shapes[near[:, 0]], inputs), kept(shapes[best], inputs)
        results["inputs"][name] = {
            "model": model,
            "retrieval": row(f"{name} retrieval", retrieved, truths, labels, ref),
            "oracle": row(f"{name} oracle", picked, truths, labels, ref),
        }
        if reproduce is not None:
            if id(truths) not in reproduced:
                reproduced[id(truths)] = reproduce(list(truths))
            ceiling = kept(reproduced[id(truths)], inputs)
            results["inputs"][name]["ceiling"] = row(
                f"{name} ceiling", ceiling, truths, labels, ref
            )
        results["picks"][name] = {
            "retrieval": [str(shape_ids[j]) for j in near[:, 0]],
            "oracle": [str(shape_ids[j]) for j in best],
            "distance": dist[:, 0].tolist(),
        }
    partials, truths, labels = train_items
    results["train"] = row("train model", complete(list(partials)), truths, labels)
    return results


def _pm(se: float | None, fmt: str) -> str:
    return " ± n/a" if se is None else f" ± {se:{fmt}}"


def _cell(row: dict, name: str) -> str:
    fmt = ".3f" if name != "cd_l1_x1e3" else ".2f"
    return f"{row[name]['mean']:{fmt}}" + _pm(row[name]["se"], fmt)


def _diff(d: dict) -> str:
    return f"{d['diff']:+.2f}" + _pm(d["se"], ".2f")


def tables(results: dict, model_name: str, k: int, kept: str = "") -> dict[str, str]:
    """One markdown table per test input, the training-split row under the depth table;
    `kept` is appended to the retrieval and oracle rows' names."""
    labels = {
        "model": f"{model_name} (test split)",
        "retrieval": f"retrieval: nearest training shape{kept}",
        "oracle": f"oracle: best of the {k} nearest, by the truth{kept}",
        "ceiling": f"ceiling: the encoder-decoder given the complete truth{kept}",
    }
    out = {}
    for name, rows in results["inputs"].items():
        n_emd = len(rows["model"]["emd_x10"]["per_shape"])
        names = {**HEADERS, "emd_x10": f"EMD x10 ({n_emd} shapes)"}
        headers = ["row", *(names[s] for s in SCORES), "CD-L1 minus the model's"]
        body = []
        for key, row in rows.items():
            vs = _diff(row["vs_model"]["cd_l1_x1e3"]) if "vs_model" in row else "-"
            body.append([labels[key], *(_cell(row, s) for s in SCORES), vs])
        if name == "depth":
            train, test = results["train"]["cd_l1_x1e3"], rows["model"]["cd_l1_x1e3"]
            missing = None in (train["se"], test["se"])
            se = None if missing else float(np.hypot(train["se"], test["se"]))
            gap = {"diff": train["mean"] - test["mean"], "se": se}
            body.append(
                [f"{model_name} (training split, view 0)"]
                + [_cell(results["train"], s) for s in SCORES]
                + [f"{_diff(gap)} (unpaired)"]
            )
        out[f"{name} ({len(rows['model']['cd_l1_x1e3']['per_shape'])} test shapes)"] = (
            markdown_table(headers, body)
        )
    return out


def run(args) -> None:
    from dpcgjax.api import load, resolve_checkpoint, weights_digest
    from dpcgjax.data.build import ensure_dataset
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.evaluation import masked_inputs

    path = resolve_checkpoint(args.weights)
    completer = load(path, model=args.model)
    digest = weights_digest(path) if path.is_file() else None  # a run folder has none
    root = ensure_dataset(args.data)
    partials, truths, labels = split_items(root, "test", args.per_category)
    by_name = {"depth": lambda: partials, "masked80": lambda: masked_inputs(truths, 0.8, 0)}
    inputs = [t for t in args.inputs.split(",") if t]
    test = {name: (by_name[name](), truths, labels) for name in inputs}
    train = load_packed(root, "train")
    bank = (train.complete, train.labels, train.model_ids)
    complete = functools.partial(
        completer.complete, keep_input=args.keep_input, fit_scan=args.fit_scan
    )
    reproduce = load(path, model="ned").complete if args.ceiling else None
    results = fit_gap(
        complete,
        test,
        split_items(root, "train", args.train_per_category),
        bank,
        k=args.k,
        eval_points=args.eval_points,
        emd_per_category=args.emd_per_category or None,
        keep_input=args.keep_input,
        reproduce=reproduce,
    )
    model_name = (
        f"{args.weights} {args.model}"
        + (" + scan fit" if args.fit_scan else "")
        + (" + input kept" if args.keep_input else "")
    )
    results.update(
        weights=str(args.weights),
        weights_sha1=digest,
        model=args.model,
        k=args.k,
        eval_points=args.eval_points,
        emd_per_category=args.emd_per_category or None,
        n_bank=len(train.complete),
        fit_scan=args.fit_scan,
        keep_input=args.keep_input,
    )
    emd_note = (
        f"the first {args.emd_per_category} shapes" if args.emd_per_category else "all shapes"
    )
    notes = [
        f"{len(train.complete)} training shapes (the base build's training split) are looked "
        "in; each partial is matched only to shapes of its own category.",
        "Means are per-category means, then their mean; ± is the standard error over the "
        "shapes (stratified by category). The last column is the row's CD-L1 minus the "
        "model's on the same shapes, ± the standard error of that paired difference.",
        f"EMD x10 is exact on random {args.eval_points}-point subsets of both clouds "
        f"(model_quality's scoring), on {emd_note} of each category; CD-L1 and F-Score on "
        "every shape. The training-split row scores view 0 of "
        f"{args.train_per_category} training shapes per category.",
        "masked80: each ground truth without the 80 % of its points nearest a random point "
        "(model_quality's masked input, seed 0); retrieval matches that input.",
    ]
    if args.ceiling:
        notes.append(
            "ceiling: the N-DPC encoder-decoder of the same weights given each complete truth "
            "(resampled to its input size) instead of the partial: what DPCG-Net decodes when "
            "G(x) reaches its training target E(truth)."
        )
    # each variant its own folder, so that the plain table is never overwritten by another
    name = (
        "fit_gap"
        + ("-fit-scan" if args.fit_scan else "")
        + ("-keep-input" if args.keep_input else "")
    )
    out = out_dir(name, args.out)
    write_results(
        out,
        f"Fit gap and retrieval floor of {model_name}",
        tables(results, model_name, args.k, ", scan kept" if args.keep_input else ""),
        results,
        notes,
    )
    print((out / "table.md").read_text())


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default="cpu-fast", help="shipped weights name, .npz or run folder")
    p.add_argument("--model", default="dpcg", choices=("dpcg", "ned"), help="DPCG-Net or N-DPC")
    p.add_argument("--data", default=None, help="dataset root (default: the embedded base set)")
    p.add_argument(
        "--per-category", type=int, default=None, help="test shapes per category (default: all)"
    )
    p.add_argument(
        "--train-per-category",
        type=int,
        default=20,
        help="training shapes per category the model is scored on (view 0)",
    )
    p.add_argument("--k", type=int, default=10, help="the oracle's candidates")
    p.add_argument("--eval-points", type=int, default=2048, help="EMD on subsets of this size")
    p.add_argument(
        "--emd-per-category",
        type=int,
        default=4,
        help="EMD (the slow score) on the first N shapes of each category (0: all)",
    )
    p.add_argument("--inputs", default=",".join(INPUTS), help="depth and / or masked80")
    p.add_argument(
        "--fit-scan",
        action="store_true",
        help="the model keeps the step of G that fits each scan (Completer's fit_scan)",
    )
    p.add_argument(
        "--keep-input",
        action="store_true",
        help="every row (model, retrieval, oracle) with the scan's own points kept in it",
    )
    p.add_argument(
        "--no-ceiling",
        dest="ceiling",
        action="store_false",
        help="leave out the ceiling row (the encoder-decoder given the complete truth)",
    )
    p.add_argument(
        "--out",
        default="results",
        help="writes <out>/fit_gap/ (fit_gap-fit-scan, fit_gap-keep-input with those flags)",
    )
    args = p.parse_args(argv)
    inputs = [t for t in args.inputs.split(",") if t]
    if not inputs or set(inputs) - set(INPUTS):
        p.error(
            f"--inputs takes a comma-separated subset of {','.join(INPUTS)}, got {args.inputs!r}"
        )
    for flag in ("per_category", "train_per_category", "k", "eval_points", "emd_per_category"):
        value = getattr(args, flag)
        if value is not None and value < (0 if flag == "emd_per_category" else 1):
            p.error(f"--{flag.replace('_', '-')} must be at least 1, got {value}")
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
