"""The recipe study: encoder-decoder variants trained for the same wall time, then scored on one
validation set (learning rate and warm-up, batch size, the alpha schedule, the widths,
augmentation).

    python -m experiments.recipe_study [--config cpu-long] [--minutes 20] [--scratch]
        [--init-from NAME_OR_PATH] [--lr LR] [--variants base,lr-x3,...] [--n-val 64]
        [--matmul-dtype float32|bfloat16] [--masked 0.8]

Each variant is the preset with a few fields changed (`VARIANTS`). It starts from the preset's
`init_from` weights (a fresh optimiser), or from scratch with `--scratch`, and trains with a
short warm-up and a constant learning rate until `--minutes` of its training loop are spent
(`train_and_evaluate(time_limit_s=...)`). Its last parameters are then scored on the same
validation items (EMD x10 exact on subsets, CD-L1 x1e3), and each against the first variant
shape by shape, with the standard error of the paired difference. Equal wall time is only fair on an
otherwise idle machine: the load average is recorded beside each row.

A finished variant is not trained again: re-running the command scores what is missing.
Writes results/recipe_study/{table.md,results.json}; the runs go to runs/recipe[-scratch]/.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
from collections.abc import Callable

import numpy as np

from dpcgjax import config as C
from dpcgjax.train import flags
from experiments import output, registry

# name -> (what changes, the change). Each is applied to the preset's ED config.
VARIANTS: dict[str, tuple[str, Callable[[C.EDConfig], C.EDConfig]]] = {
    "base": ("the preset as it is", lambda c: c),
    "lr-x3": ("learning rate x3", lambda c: dataclasses.replace(c, lr=3 * c.lr)),
    "lr-div3": ("learning rate / 3", lambda c: dataclasses.replace(c, lr=c.lr / 3)),
    "batch-half": (
        "half the batch",
        lambda c: dataclasses.replace(c, batch_size=max(1, c.batch_size // 2)),
    ),
    "batch-x2": ("twice the batch", lambda c: dataclasses.replace(c, batch_size=2 * c.batch_size)),
    "alpha-paper": (
        "the paper's alpha steps 0.01, 0.1, 0.5, 1.0, at steps 20, 40, 60",
        lambda c: dataclasses.replace(
            c, alpha_boundaries=(20, 40, 60), alpha_values=(0.01, 0.1, 0.5, 1.0)
        ),
    ),
    "alpha-x4": (
        "eq. 1's alpha x4 (the dense CD term weighs as much as the coarse EMD)",
        lambda c: dataclasses.replace(c, alpha_values=tuple(4 * a for a in c.alpha_values)),
    ),
    "no-augment": (
        "augmentation off",
        lambda c: dataclasses.replace(c, augment=dataclasses.replace(c.augment, enabled=False)),
    ),
    "gt-half": (
        "half the ground-truth points in the dense CD",
        lambda c: dataclasses.replace(c, n_gt=8192),
    ),
    "grid-4": (
        "fold a random 4 of the 16 grid offsets per training step",
        lambda c: dataclasses.replace(c, train_grid=4),
    ),
    "debiased": (
        "the coarse EMD as the debiased Sinkhorn divergence",
        lambda c: dataclasses.replace(c, train_emd="debiased"),
    ),
    "mask-aug": (
        "a quarter of the partials masked (the truth without 30-85 % nearest a random point)",
        lambda c: dataclasses.replace(
            c, augment=dataclasses.replace(c.augment, enabled=True, mask_prob=0.25)
        ),
    ),
    "paper-widths": (
        "the paper's local features (k 16, [64, 128, 256]) and dense MLP [512, 512]",
        lambda c: _widths(c, local_k=16, local_mlp=(64, 128, 256), fold_mlp=(512, 512)),
    ),
    "mid-widths": (
        "local features k 12, [48, 96, 192] and dense MLP [384, 384] (between cpu and paper)",
        lambda c: _widths(c, local_k=12, local_mlp=(48, 96, 192), fold_mlp=(384, 384)),
    ),
    "coarse-wide": (
        "the coarse MLP [2048, 2048] (the paper's is [1024, 1024])",
        lambda c: _widths(c, coarse_mlp=(2048, 2048)),
    ),
}
# No shipped weights have these shapes, so they can only start from scratch.
SCRATCH_ONLY = ("paper-widths", "mid-widths", "coarse-wide")
WARMUP_STEPS = 20


def _widths(cfg: C.EDConfig, **sizes) -> C.EDConfig:
    """The config with the model's sizes changed and everything else (matmul precision too)
    kept."""
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **sizes))


def study_config(base: C.EDConfig, variant: str, scratch: bool) -> C.EDConfig:
    """The variant's config for a time-limited run: a short warm-up, then a constant learning
    rate (the number of steps a budget buys differs between variants), no step limit."""
    cfg = VARIANTS[variant][1](base)
    cfg = dataclasses.replace(
        cfg,
        num_steps=10**9,
        lr_kind="cosine",
        warmup_steps=WARMUP_STEPS,
        lr_decay_steps=10**9,
        eval_every=10**9,
        init_from=None if scratch else cfg.init_from,
    )
    if not scratch and cfg.init_from is None:
        raise ValueError(f"preset {base.name!r} has no init_from weights; pass --scratch")
    return cfg


def score_config(base: C.EDConfig, n_val: int, eval_points: int) -> C.EDConfig:
    """One validation protocol for every variant (the base's data, seed and batch size)."""
    return dataclasses.replace(base, n_val=n_val, eval_points=eval_points)


def train_variant(cfg: C.EDConfig, workdir: pathlib.Path, minutes: float) -> dict:
    """Trains one variant for `minutes` (once: a workdir with a study.json is done). An
    interrupted variant resumes with what is left of its budget."""
    done = workdir / "study.json"
    if done.exists():
        row = json.loads(done.read_text())
        if row["minutes"] == minutes:
            return row
        raise ValueError(
            f"{workdir} was trained for {row['minutes']} minutes, not {minutes}: "
            "use another --runs folder"
        )
    from dpcgjax.train import ed, loop

    load = os.getloadavg()[0]
    left = 60 * minutes - spent_seconds(workdir)
    summary = ed.train_and_evaluate(cfg, workdir, time_limit_s=max(left, 0.0))
    train = [r for r in loop.read_metrics(workdir / "metrics.jsonl") if r["split"] == "train"]
    row = {
        "minutes": minutes,
        "steps": summary["step"],
        "samples": summary["step"] * cfg.batch_size,
        "train_loss_end": float(np.mean([r["loss"] for r in train[-5:]])),
        "load_avg": [round(load, 2), round(os.getloadavg()[0], 2)],
    }
    done.write_text(json.dumps(row, indent=2))
    return row


def spent_seconds(workdir: pathlib.Path) -> float:
    """Training seconds already in a variant's metrics (0 for a new one)."""
    from dpcgjax.train import loop
    from experiments.learning_curve import wall_seconds

    path = workdir / "metrics.jsonl"
    if not path.exists():
        return 0.0
    return max(wall_seconds(loop.read_metrics(path, drop_torn=True)).values(), default=0.0)


def run(args) -> dict:
    from dpcgjax.runs import load_ed
    from experiments.learning_curve import start_point, validation_shapes

    base, _ = C.preset(args.config)
    if args.data:
        base = dataclasses.replace(base, data=dataclasses.replace(base.data, root=args.data))
    if args.init_from:
        base = dataclasses.replace(base, init_from=args.init_from)
    if args.lr:
        base = dataclasses.replace(base, lr=args.lr)
    base = C.with_matmul_dtype(base, args.matmul_dtype)
    variants = parse_variants(args.variants, args.scratch)
    ref = score_config(base, args.n_val, args.eval_points)
    runs = pathlib.Path(args.runs) / ("recipe-scratch" if args.scratch else "recipe")
    results = {}
    # The weights every variant starts from, scored the same way: the row to beat.
    first = None if args.scratch else start_point(base.init_from, ref, args.masked)
    for name in variants:
        cfg = study_config(base, name, args.scratch)
        row = train_variant(cfg, runs / name, args.minutes)
        params, trained = load_ed(runs / name, which="latest")
        results[name] = {**row, **validation_shapes(params, trained.model, ref)}
        if args.masked is not None:
            results[name]["masked"] = validation_shapes(params, trained.model, ref, args.masked)
        print(f"[recipe] {name}: {_brief(results[name])}")
    first_name = variants[0]
    start = "from scratch" if args.scratch else f"from `{base.init_from}` (fresh optimiser)"
    rows = [
        [
            name,
            VARIANTS[name][0],
            r["steps"],
            r["samples"],
            r["train_loss_end"],
            r["emd_x10"],
            r["cd_l1_x1e3"],
            *paired_cells(r, results[first_name]),
            "{:.1f} -> {:.1f}".format(*r["load_avg"]),
        ]
        for name, r in results.items()
    ]
    if first is not None:
        change = f"`{base.init_from}` as it is"
        row = ["(start)", change, 0, 0, "", first["emd_x10"], first["cd_l1_x1e3"], "", "", ""]
        rows.insert(0, row)
    headers = ["variant", "change", "steps", "samples", "train loss (end)", "EMD x10"]
    headers += ["CD-L1 x1e3", f"EMD x10 - {first_name}'s", f"CD-L1 - {first_name}'s", "load"]
    tables = {"Variants": output.markdown_table(headers, rows)}
    if args.masked is not None:
        tables[f"{args.masked:.0%} missing"] = masked_table(results, first_name, first)
    notes = [
        f"Preset `{base.name}` ({base.data.root or 'the embedded set'}), {start}, base learning "
        f"rate {base.lr:g}; each variant "
        f"trained for {args.minutes:g} minutes of its training loop (compile included), with a "
        f"{WARMUP_STEPS}-step warm-up and then a constant learning rate; its last parameters "
        "scored.",
        f"Validation: {args.n_val} shapes of the validation split (view 0), EMD x10 exact on "
        f"random {args.eval_points}-point subsets, CD-L1 x1e3 on the full clouds.",
        f"The two differences are against `{first_name}` on the same shapes, ± the standard "
        "error of the paired per-shape differences (stratified by category): a difference "
        "within about two standard errors is a tie.",
        "Load: the 1-minute load average when the variant started and ended (2 cores; above "
        "about 2.5 the run shared them, and its row is not at equal wall time).",
    ]
    if args.masked is not None:
        notes.append(
            f"{args.masked:.0%} missing: the same shapes, each input the truth without the "
            f"{args.masked:.0%} of its points nearest a random one of them (the masking test's "
            "inputs), scored the same way."
        )
    out = output.out_dir("recipe_study" + ("-scratch" if args.scratch else ""), args.out)
    data = {"config": base.name, "scratch": args.scratch, "minutes": args.minutes, **results}
    data["masked_ratio"] = args.masked
    if first is not None:
        data["start"] = {"init_from": base.init_from, **first}
    output.write_results(out, "Recipe study at equal wall time", tables, data, notes)
    print((out / "table.md").read_text())
    return results


def masked_table(results: dict, first_name: str, first: dict | None) -> str:
    """The variants' scores on the masked inputs, each against the first variant's."""
    rows = [
        [
            name,
            r["masked"]["emd_x10"],
            r["masked"]["cd_l1_x1e3"],
            *paired_cells(r["masked"], results[first_name]["masked"]),
        ]
        for name, r in results.items()
    ]
    if first is not None and "masked" in first:
        start = first["masked"]
        rows.insert(0, ["(start)", start["emd_x10"], start["cd_l1_x1e3"], "", ""])
    headers = ["variant", "EMD x10", "CD-L1 x1e3", f"EMD x10 - {first_name}'s"]
    return output.markdown_table(headers + [f"CD-L1 - {first_name}'s"], rows)


def paired_cells(row: dict, ref: dict) -> list[str]:
    """The row's EMD x10 and CD-L1 minus `ref`'s, shape by shape: "diff ± se" each ("-" for
    `ref` itself)."""
    from experiments.fit_gap import category_mean_se

    if row is ref:
        return ["-", "-"]
    cells = []
    for key, digits in (("emd_x10", 4), ("cd_l1_x1e3", 2)):
        d = np.subtract(row["per_shape"][key], ref["per_shape"][key])
        diff, se = category_mean_se(d, row["labels"])
        cells.append(f"{diff:+.{digits}f} ± " + ("n/a" if se is None else f"{se:.{digits}f}"))
    return cells


def _brief(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("per_shape", "labels")}


def parse_variants(text: str, scratch: bool) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in VARIANTS]
    if bad or not names:
        raise ValueError(
            f"--variants: unknown {bad or text!r}; expected a comma-separated subset of "
            + ",".join(VARIANTS)
        )
    if not scratch and (need := [n for n in names if n in SCRATCH_ONLY]):
        raise ValueError(f"--variants: {','.join(need)} can only start from scratch (--scratch)")
    return names


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="cpu-long", choices=sorted(C.PRESETS))
    p.add_argument("--data", default=None, help="dataset root (default: the preset's)")
    p.add_argument("--minutes", type=float, default=20.0, help="wall budget of each variant")
    p.add_argument("--scratch", action="store_true", help="start every variant from scratch")
    p.add_argument(
        "--init-from",
        default=None,
        metavar="NAME_OR_PATH",
        help="the weights every variant starts from (default: the preset's init_from)",
    )
    p.add_argument(
        "--lr", type=float, default=None, help="the base learning rate (default: the preset's)"
    )
    default = ",".join(n for n in VARIANTS if n not in SCRATCH_ONLY)
    p.add_argument("--variants", default=default, help="comma-separated subset of VARIANTS")
    flags.add_matmul_dtype(p)
    p.add_argument(
        "--masked",
        type=float,
        default=None,
        metavar="RATIO",
        help="also score every variant on the masking test's inputs at this ratio (e.g. 0.8)",
    )
    p.add_argument("--n-val", type=flags.count(1), default=64, help="validation shapes")
    p.add_argument("--eval-points", type=flags.count(1), default=1024, help="EMD subset size")
    p.add_argument("--runs", default="runs", help="folder of the study's runs")
    p.add_argument("--out", default="results", help="results folder")
    args = p.parse_args(argv)
    if args.minutes <= 0:
        p.error(f"--minutes must be > 0, got {args.minutes:g}")
    if args.masked is not None and not 0 < args.masked < 1:
        p.error(f"--masked must be in (0, 1), got {args.masked:g}")
    if args.lr is not None and args.lr <= 0:
        p.error(f"--lr must be > 0, got {args.lr:g}")
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
