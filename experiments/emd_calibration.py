"""The tables' subset EMD against the paper's full-resolution EMD, per model.

Every table scores EMD exactly on random 1024- or 2048-point subsets of the output and the
truth; the paper's metric is the EMD of the whole 16384-point clouds. For each shape of the
test split this computes both: the certified solver's bracket at full resolution (`emd(...,
method="certified", return_bounds=True)`: a feasible dual below, a real matching above) and
the exact EMD of seeded subsets, then reports per model the ratio of the means.

    python -m experiments.emd_calibration [--weights cpu-long] [--models ned,dpcg]
        [--per-category 8] [--inputs depth] [--out results/emd_calibration] [--report-only]

Each pair's row is appended to OUT/rows.jsonl as soon as it is done (one full-resolution pair
takes one to several minutes on 2 cores), so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from dpcgjax.data.pcn import CATEGORIES
from experiments import registry

SUBSETS = (1024, 2048)
# The tables' bracket: half the solver's default (1 %), since the models they compare differ
# by about 1 %; their committed rows were all solved at it.
TABLE_GAP = 0.005


def pair_row(
    pred: np.ndarray, gt: np.ndarray, seed: int, subsets=SUBSETS, gap: float = TABLE_GAP
) -> dict:
    """Full-resolution certified EMD x10 with its bracket (at most `gap`), and exact EMD x10
    on one seeded random subset per size in `subsets`, of one completion pred [N, 3] against
    gt [N, 3]."""
    from dpcgjax.evaluation import subsample
    from dpcgjax.losses import emd

    rng = np.random.default_rng(seed)
    row = {}
    for m in subsets:
        pair = subsample(pred, m, rng)[None], subsample(gt, m, rng)[None]
        row[f"sub{m}"] = 10.0 * float(emd(*pair)[0])
    c0 = time.process_time()
    t0 = time.perf_counter()
    out = emd(pred[None], gt[None], method="certified", gap=gap, return_bounds=True, progress=False)
    row["full_lower"] = 10.0 * float(out.lower[0])
    row["full_upper"] = 10.0 * float(out.upper[0])
    row["seconds"] = round(time.perf_counter() - t0, 1)
    row["cpu_seconds"] = round(time.process_time() - c0, 1)
    return row


def subset_sizes(row: dict) -> list[int]:
    """The subset sizes a row holds ("sub1024" -> 1024)."""
    return sorted(int(k[3:]) for k in row if k.startswith("sub"))


def summarise(rows: list[dict]) -> dict:
    """Per model: the means of the full-resolution bounds and of each subset EMD, the ratio of
    each subset mean to the full-resolution mean (upper bound), the per-shape ratio's spread
    and the subset's rank correlation with the full value across shapes."""
    from scipy.stats import spearmanr

    full = np.array([r["full_upper"] for r in rows])
    lower = np.array([r["full_lower"] for r in rows])
    out = {
        "n": len(rows),
        "full_lower": float(lower.mean()),
        "full_upper": float(full.mean()),
        "bracket_max": float(np.max((full - lower) / full)),
        "cpu_seconds_median": float(np.median([r["cpu_seconds"] for r in rows])),
    }
    for m in subset_sizes(rows[0]):
        sub = np.array([r[f"sub{m}"] for r in rows])
        ratio = sub / full
        out[f"sub{m}"] = float(sub.mean())
        out[f"ratio{m}"] = float(sub.mean() / full.mean())
        out[f"ratio{m}_range"] = [float(ratio.min()), float(ratio.max())]
        out[f"spearman{m}"] = float(spearmanr(sub, full).statistic) if len(rows) > 2 else None
    return out


def table(summary: dict[str, dict], weights: str, inputs: str) -> str:
    lines = [
        f"# Subset EMD against full-resolution EMD ({weights} weights, {inputs} inputs)",
        "",
        "EMD x10, means over the shapes. Full: the certified solver on the whole 16384-point "
        "clouds (lower: a feasible dual; upper: the cost of a real matching, the value used). "
        "Subsets: the exact EMD (scipy LSA) of one seeded random subset of each cloud, as the "
        "tables score it. Ratio: subset mean over full mean (range: per shape). Spearman: "
        "the subset's rank correlation with the full value across shapes.",
        "",
        "| model | shapes | full (lower / upper) | worst bracket | 1024 subset | ratio (range) | "
        "Spearman | 2048 subset | ratio (range) | Spearman | CPU s / pair (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    names = {"ned": "N-DPC", "dpcg": "DPCG-Net"}
    for model, s in summary.items():
        cells = [
            names.get(model, model),
            str(s["n"]),
            f"{s['full_lower']:.4f} / {s['full_upper']:.4f}",
        ]
        cells.append(f"{100 * s['bracket_max']:.2f} %")
        for m in SUBSETS:  # the columns of the header
            lo, hi = s[f"ratio{m}_range"]
            rho = s[f"spearman{m}"]
            cells += [
                f"{s[f'sub{m}']:.4f}",
                f"{s[f'ratio{m}']:.3f} ({lo:.2f}-{hi:.2f})",
                "" if rho is None else f"{rho:.3f}",
            ]
        cells.append(f"{s['cpu_seconds_median']:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def read_rows(path: pathlib.Path) -> list[dict]:
    """The rows already written (a torn last line from a kill is dropped)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def score_missing(args, done: set, path: pathlib.Path, run_key: dict) -> list[dict]:
    """Completes and scores the (model, item) pairs not in `done`, appending each row to
    `path` as soon as it is done -> the new rows."""
    from tqdm.auto import tqdm

    from dpcgjax.api import load
    from experiments.model_quality import test_inputs

    partials, masked80, completes, labels = test_inputs(args.per_category)
    inputs = {"depth": partials, "masked80": masked80}[args.inputs]
    rows = []
    for model in args.models:
        todo = [i for i in range(len(completes)) if (model, i) not in done]
        if not todo:
            continue
        preds = load(args.weights, model=model).complete([inputs[i] for i in todo])
        for i, pred in zip(todo, tqdm(preds, desc=f"{model} pairs", total=len(todo))):
            gt = np.asarray(completes[i], np.float32)
            row = {**run_key, "model": model, "item": i, "category": CATEGORIES[int(labels[i])]}
            row.update(pair_row(np.asarray(pred, np.float32), gt, seed=args.seed + i))
            with path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            rows.append(row)
    return rows


def run(args) -> dict:
    from dpcgjax.api import weights_digest

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "rows.jsonl"
    rows = read_rows(path)
    run_key = {
        "weights": args.weights,
        "weights_sha1": weights_digest(args.weights),
        "inputs": args.inputs,
        "per_category": args.per_category,
    }
    # the file's SHA-1 decides, not its name: rows of a weights file that was shipped once go on
    # from its copy (e.g. `git show REV:dpcgjax/weights/cpu-long.npz`), under their first name
    found = {k: rows[0].get(k) for k in run_key} if rows else run_key
    if any(found[k] != run_key[k] for k in ("weights_sha1", "inputs", "per_category")):
        raise ValueError(f"{path} holds rows of {found}, not {run_key}: use another --out")
    run_key["weights"] = found["weights"]
    if not args.report_only:
        rows += score_missing(args, {(r["model"], r["item"]) for r in rows}, path, run_key)
    summary = {
        m: summarise([r for r in rows if r["model"] == m])
        for m in args.models
        if any(r["model"] == m for r in rows)
    }
    (out / "results.json").write_text(json.dumps({**run_key, "models": summary}, indent=2))
    (out / "table.md").write_text(table(summary, run_key["weights"], args.inputs))
    print((out / "table.md").read_text())
    return summary


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default="cpu-long", help="shipped weights name or .npz path")
    p.add_argument("--models", default="ned,dpcg", help="N-DPC (ned) and / or DPCG-Net (dpcg)")
    p.add_argument("--per-category", type=int, default=8, help="test shapes per category")
    p.add_argument("--inputs", default="depth", choices=("depth", "masked80"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/emd_calibration")
    p.add_argument(
        "--report-only", action="store_true", help="only rewrite the table from OUT/rows.jsonl"
    )
    args = p.parse_args(argv)
    args.models = [m for m in args.models.split(",") if m]
    bad = [m for m in args.models if m not in ("ned", "dpcg")]
    if bad or not args.models:
        p.error(f"--models takes ned and / or dpcg, got {args.models}")
    if args.per_category < 1:
        p.error(f"--per-category must be >= 1, got {args.per_category}")
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
