"""The long run's validation curve against samples seen and wall time, with the shipped `cpu`
encoder-decoder (where it started) scored on the same validation items.

    python -m experiments.learning_curve [--run runs/ed-cpu-long] [--start cpu]

Writes results/learning_curve.png and results/learning_curve.md.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from dpcgjax import config as C
from dpcgjax.train import loop


def start_point(name: str, cfg: C.EDConfig) -> dict:
    """The validation figures of the weights the run started from, with the run's own eval."""
    from dpcgjax.api import load_weights, resolve_checkpoint
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.evaluation import evaluate
    from dpcgjax.train.ed import _predictor, eval_config, resolve_data, validation_items

    params, start_cfg, _, _ = load_weights(resolve_checkpoint(name))
    items = validation_items(load_packed(resolve_data(cfg), "val"), cfg.n_val, cfg.seed)
    m = evaluate(_predictor(params, start_cfg.model), *items, eval_config(cfg))
    samples = start_cfg.num_steps * start_cfg.batch_size
    return {"samples": samples, "emd_x10": m["emd_x10"], "cd_l1_x1e3": m["cd_l1_x1e3"]}


def curve(run: pathlib.Path, cfg: C.EDConfig, start_samples: int) -> list[dict]:
    """One row per validation step: samples seen in all (the start's, then this run's), wall
    hours of this run (from the metrics' timestamps; sittings' gaps are left out)."""
    rows = loop.read_metrics(run / "metrics.jsonl")
    t, last, wall = {}, None, 0.0
    for r in rows:
        if r["split"] == "train":
            if (
                last is not None and r["time"] - last < 600
            ):  # a longer gap is a pause between sittings
                wall += r["time"] - last
            last = r["time"]
        t[r["step"]] = wall
    return [
        {
            "step": r["step"],
            "samples": start_samples + r["step"] * cfg.batch_size,
            "wall_h": t.get(r["step"], wall) / 3600,
            "emd_x10": r["emd_x10"],
            "cd_l1_x1e3": r["cd_l1_x1e3"],
        }
        for r in rows
        if r["split"] == "val"
    ]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default="runs/ed-cpu-long")
    p.add_argument("--start", default="cpu", help="the weights the run started from")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    run = pathlib.Path(args.run)
    cfg = C.from_dict(C.EDConfig, json.loads((run / "config.json").read_text()))
    s = start_point(args.start, cfg)
    rows = curve(run, cfg, s["samples"])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label in zip(axes, ("emd_x10", "cd_l1_x1e3"), ("EMD x10", "CD-L1 x1e3")):
        ax.plot(
            [s["samples"]] + [r["samples"] for r in rows],
            [s[key]] + [r[key] for r in rows],
            "o-",
            label=f"{cfg.name} (from {args.start})",
        )
        ax.plot([s["samples"]], [s[key]], "s", color="k", label=f"shipped {args.start}")
        ax.set(xlabel="samples seen", title=f"validation {label} ({cfg.n_val} shapes)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = pathlib.Path(args.out)
    fig.savefig(out / "learning_curve.png", dpi=100)
    lines = [
        f"# Validation curve of `{run}` ({cfg.n_val} validation shapes, view 0; EMD x10 exact on "
        f"{cfg.eval_points}-point subsets)",
        "",
        "| weights | step | samples seen | wall h (this run) | EMD x10 | CD-L1 x1e3 |",
        "|---|---|---|---|---|---|",
        f"| shipped {args.start} | - | {s['samples']} | - | {s['emd_x10']:.3f} | "
        f"{s['cd_l1_x1e3']:.2f} |",
    ]
    lines += [
        f"| {cfg.name} | {r['step']} | {r['samples']} | {r['wall_h']:.2f} | {r['emd_x10']:.3f} | "
        f"{r['cd_l1_x1e3']:.2f} |"
        for r in rows
    ]
    (out / "learning_curve.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
