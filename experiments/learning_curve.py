"""The long run's validation curve against samples seen and wall time, with the shipped `cpu`
encoder-decoder (where it started) scored on the same validation items.

    python -m experiments.learning_curve [--run runs/ed-cpu-long] [--start cpu]
        [--then runs/ed-cpu-wide [--then runs/ed-cpu-s3 ...]]

Each `--then` adds a later stage, a run that started (`--init-from`) from the best checkpoint of the
run before it. Its own validation rows are on its own data's validation split; its best and
latest checkpoints are also scored on the first run's validation items, so that the curve
stays on one set.

Writes results/learning_curve_samples.png and results/learning_curve.md (`experiments.cost_curve`
draws results/learning_curve.png from that table, against core-hours).
"""

from __future__ import annotations

import argparse
import json
import pathlib

from dpcgjax import config as C
from dpcgjax.train import loop
from experiments import registry


def run_config(run: pathlib.Path) -> C.EDConfig:
    from dpcgjax.runs import read_ed_config as read_config

    return read_config(json.loads((run / "config.json").read_text()))


def validation_score(params, model_cfg: C.ModelConfig, cfg: C.EDConfig) -> dict:
    """EMD x10 and CD-L1 x1e3 of `params` on `cfg`'s validation items, with `cfg`'s eval."""
    shapes = validation_shapes(params, model_cfg, cfg)
    return {"emd_x10": shapes["emd_x10"], "cd_l1_x1e3": shapes["cd_l1_x1e3"]}


def validation_shapes(
    params, model_cfg: C.ModelConfig, cfg: C.EDConfig, mask_ratio: float | None = None
) -> dict:
    """The validation figures of `params` with each shape's, so that two models on the same
    items compare pair by pair: {"emd_x10", "cd_l1_x1e3"} (means of the per-category means, as
    `evaluation.evaluate` takes them), "labels" [M] and "per_shape": {score: [M]}.

    `mask_ratio`: the inputs are the masking test's (each truth without that fraction nearest a
    random point, seeded by `cfg.seed`) instead of the depth views."""
    from dpcgjax import metrics
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.data.synthetic import CATEGORIES
    from dpcgjax.evaluation import complete_items, masked_inputs, score_items
    from dpcgjax.train.ed import eval_config, predictor, resolve_data, validation_items

    partials, completes, labels = validation_items(
        load_packed(resolve_data(cfg), "val"), cfg.n_val, cfg.seed
    )
    if mask_ratio is not None:
        partials = masked_inputs(completes, mask_ratio, seed=cfg.seed)
    ecfg = eval_config(cfg)
    dense, rng = complete_items(predictor(params, model_cfg), partials, ecfg)
    items = score_items(dense, completes, ecfg, rng)
    names = [CATEGORIES[int(c)] for c in labels]
    out: dict = {"labels": [int(c) for c in labels], "per_shape": {}}
    for key in ("emd_x10", "cd_l1_x1e3"):
        out[key] = metrics.per_category_mean(items[key], names)[1]
        out["per_shape"][key] = [float(v) for v in items[key]]
    return out


def start_point(name: str, cfg: C.EDConfig, mask_ratio: float | None = None) -> dict:
    """The validation figures of the weights the run started from, with the run's own eval;
    with `mask_ratio`, also {"masked": the figures on the masking test's inputs}."""
    from dpcgjax.api import load_weights, resolve_checkpoint

    params, start_cfg, _, _ = load_weights(resolve_checkpoint(name))
    samples = start_cfg.num_steps * start_cfg.batch_size
    out = {"samples": samples, **validation_score(params, start_cfg.model, cfg)}
    if mask_ratio is not None:
        masked = validation_shapes(params, start_cfg.model, cfg, mask_ratio)
        out["masked"] = {k: masked[k] for k in ("emd_x10", "cd_l1_x1e3")}
    return out


PAUSE_S = 600  # a gap between two metrics rows longer than this is a pause, not training


def wall_seconds(rows: list[dict]) -> dict[int, float]:
    """Wall seconds of training at each step, from the metrics' timestamps; a gap of over ten
    minutes between rows is a pause between runs and is left out."""
    t, last, wall = {}, None, 0.0
    for r in rows:
        if r["split"] == "train":
            if last is not None and r["time"] - last < PAUSE_S:
                wall += r["time"] - last
            last = r["time"]
        t[r["step"]] = wall
    return t


def curve(run: pathlib.Path, cfg: C.EDConfig, start_samples: int) -> list[dict]:
    """One row per validation step: samples seen in all (the start's, then this run's) and wall
    hours of this run."""
    rows = loop.read_metrics(run / "metrics.jsonl")
    t = wall_seconds(rows)
    last = max(t.values(), default=0.0)
    return [
        {
            "step": r["step"],
            "samples": start_samples + r["step"] * cfg.batch_size,
            "wall_h": t.get(r["step"], last) / 3600,
            "emd_x10": r["emd_x10"],
            "cd_l1_x1e3": r["cd_l1_x1e3"],
        }
        for r in rows
        if r["split"] == "val"
    ]


def checkpoint_points(run: pathlib.Path, ref: C.EDConfig, start_samples: int) -> list[dict]:
    """The run's best and latest checkpoints scored on `ref`'s validation items."""
    from dpcgjax.runs import load_ed_state

    out = []
    for which in ("best", "latest"):
        state, cfg = load_ed_state(run, which)
        step = int(state.step)
        row = {"which": which, "step": step, "samples": start_samples + step * cfg.batch_size}
        out.append({**row, **validation_score(state.params, cfg.model, ref)})
    return out


def plot(series: list[tuple[str, list[dict], str]], n_val: int, path: pathlib.Path) -> None:
    """series: (label, rows with samples / emd_x10 / cd_l1_x1e3, matplotlib format)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label in zip(axes, ("emd_x10", "cd_l1_x1e3"), ("EMD x10", "CD-L1 x1e3")):
        for name, rows, fmt in series:
            ax.plot([r["samples"] for r in rows], [r[key] for r in rows], fmt, label=name)
        ax.set(xlabel="samples seen", title=f"validation {label} ({n_val} shapes)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def table_row(name: str, r: dict) -> str:
    wall = f"{r['wall_h']:.2f}" if "wall_h" in r else "-"
    return (
        f"| {name} | {r.get('step', '-')} | {r['samples']} | {wall} | {r['emd_x10']:.3f} | "
        f"{r['cd_l1_x1e3']:.2f} |"
    )


HEAD = [
    "| weights | step | samples seen | wall h (this run) | EMD x10 | CD-L1 x1e3 |",
    "|---|---|---|---|---|---|",
]


def run(args) -> None:
    first = pathlib.Path(args.run)
    cfg = run_config(first)
    s = start_point(args.start, cfg)
    rows = curve(first, cfg, s["samples"])
    series = [
        (f"{cfg.name} (from {args.start})", [s] + rows, "o-"),
        (f"shipped {args.start}", [s], "ks"),
    ]
    lines = [
        f"# Validation curve of `{first}` ({cfg.n_val} validation shapes, view 0; EMD x10 exact "
        f"on {cfg.eval_points}-point subsets)",
        "",
        *HEAD,
        table_row(f"shipped {args.start}", s),
        *(table_row(cfg.name, r) for r in rows),
    ]
    prev, prev_begin, prev_cfg = first, s["samples"], cfg
    prev_best = None  # the previous stage's best, scored on the first run's items
    for then in (pathlib.Path(t) for t in args.then):
        then_cfg = run_config(then)
        best_step = _best_step(prev)  # where --init-from started this stage
        begin = prev_begin + best_step * prev_cfg.batch_size
        if prev_best is None:
            prev_best = [r for r in rows if r["step"] == best_step] or rows[-1:]
        points = checkpoint_points(then, cfg, begin)
        series.append((f"{then.name} (from {prev.name} best)", prev_best + points, "o--"))
        own = curve(then, then_cfg, begin)
        data = then_cfg.data.root or "the embedded set"
        lines += [
            "",
            f"## Then `{then}`: from `{prev}`'s best checkpoint, trained on {data}",
            "",
            f"On the validation items above ({cfg.n_val} shapes of `{first}`'s data):",
            "",
            *HEAD,
            *(table_row(f"{then.name} {r['which']}", r) for r in points),
            "",
            f"Its own validation rows ({then_cfg.n_val} shapes of {data}'s validation split):",
            "",
            *HEAD,
            *(table_row(then.name, r) for r in own),
        ]
        prev, prev_begin, prev_cfg = then, begin, then_cfg
        prev_best = [r for r in points if r["which"] == "best"]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot(series, cfg.n_val, out / "learning_curve_samples.png")
    (out / "learning_curve.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _best_step(run: pathlib.Path) -> int:
    """The step of the run's best checkpoint (where a later stage's --init-from starts)."""
    from dpcgjax.runs import load_ed_state

    return int(load_ed_state(run, "best")[0].step)


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default="runs/ed-cpu-long")
    p.add_argument("--start", default="cpu", help="the weights the run started from")
    p.add_argument(
        "--then",
        action="append",
        default=[],
        help="a later stage, started from the best of the run before it (repeatable, in order)",
    )
    p.add_argument("--out", default="results")
    return p.parse_args(argv)


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
