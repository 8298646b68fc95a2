"""The training budget of Tables I-III's encoder-decoders: each run's samples seen, wall time
and validation curve, and whether its validation EMD has flattened.

    python -m experiments.curves [--config tables] [--models fc,folding,topnet,pcn,ned]

Everything is read from the runs themselves (`summary.json`, `config.json`, `metrics.jsonl`),
never from the preset: samples seen = the run's final step times its batch size; wall time =
the training loop's time summed over the logged rows (validation and checkpoints included,
process start-up and data loading not). A model has flattened when over the last 20 % of its
steps its validation EMD improves by under 3 %: the validation EMD (the better of the raw and
the EMA parameters, as a run selects its checkpoint) at the last evaluation at or before 80 %
of the run's steps, against the final one. Writes `curves/validation_emd.png` (every model's
validation EMD against samples seen), `table.md` and `results.json`; missing runs are trained
first, unless `--no-train`.
"""

from __future__ import annotations

import json
import pathlib

from experiments import output, registry

ED_MODELS = ("fc", "folding", "topnet", "pcn", "ned")  # the tables' encoder-decoders
DECODER = {"ned": "ndpc"}
FLAT_WINDOW = 0.2  # the last fraction of a run's steps the rule looks at
FLAT_TOLERANCE = 0.03  # under this relative improvement over the window counts as flat
FIGURE = "validation_emd.png"


def loop_seconds(rows: list[dict], batch_size: int) -> float:
    """The training loop's wall seconds from its train rows: each row's rate covers the steps
    since the row before it (validation and checkpoints included)."""
    total, prev = 0.0, 0
    for r in rows:
        if r["split"] == "train" and r.get("samples_per_s"):
            total += (r["step"] - prev) * batch_size / r["samples_per_s"]
            prev = r["step"]
    return total


def flattening(curve: list[tuple[int, float]], final_step: int) -> dict:
    """The flattening rule on `curve` [(step, validation EMD)]: the EMD at the last evaluation
    at or before (1 - FLAT_WINDOW) of `final_step` (the first evaluation if none is), the final
    EMD, the relative improvement between them and whether it is under FLAT_TOLERANCE."""
    if not curve:
        raise ValueError("flattening: the run logged no validation row")
    cut = (1 - FLAT_WINDOW) * final_step
    before = [p for p in curve if p[0] <= cut] or curve[:1]
    (s0, e0), (s1, e1) = before[-1], curve[-1]
    improvement = (e0 - e1) / e0
    return {
        "from_step": s0,
        "to_step": s1,
        "emd_from": e0,
        "emd_to": e1,
        "improvement": improvement,
        "flat": bool(improvement < FLAT_TOLERANCE),
    }


def run_record(workdir: pathlib.Path) -> dict:
    """Samples, steps, batch size, wall seconds, validation curve and flattening of a finished
    encoder-decoder run in `workdir`. Each validation row scores as the run picked its best
    checkpoint (`selection_score`: the better of raw and EMA)."""
    from dpcgjax.train import loop
    from dpcgjax.train.states import selection_score

    summary = json.loads((workdir / "summary.json").read_text())
    cfg = json.loads((workdir / "config.json").read_text())
    rows = loop.read_metrics(workdir / "metrics.jsonl", drop_torn=True)
    batch, step = int(cfg["batch_size"]), int(summary["step"])
    begin = int(cfg.get("start_step", 0))
    curve = [(r["step"], selection_score(r)) for r in rows if r["split"] == "val"]
    return {
        "workdir": str(workdir),
        "steps": step - begin,
        "batch_size": batch,
        "samples": (step - begin) * batch,
        "wall_s": loop_seconds(rows, batch),
        "curve": [{"step": s, "samples": (s - begin) * batch, "emd_x10": e} for s, e in curve],
        "flattening": flattening(curve, step),
    }


def recipe(cfg: dict) -> str:
    """One sentence of the training recipe a run's `config.json` records."""
    lr = (
        f"warm-up {cfg['warmup_steps']} steps then cosine {cfg['lr']:g} -> {cfg['lr_min']:g}"
        if cfg["lr_kind"] == "cosine"
        else f"{cfg['lr']:g} x{cfg['lr_decay_rate']:g} every {cfg['lr_decay_steps']} steps"
    )
    alpha = ", ".join(
        f"{v:g}" + (f" to step {b}" if b is not None else "")
        for v, b in zip(cfg["alpha_values"], [*cfg["alpha_boundaries"], None])
    )
    grid = cfg.get("train_grid")
    parts = [
        f"Adam, batch {cfg['batch_size']}, {cfg['num_steps']} steps, lr {lr}",
        f"eq. 1's alpha {alpha}",
        f"{cfg['model']['matmul_dtype']} matmuls",
        f"EMA {cfg['ema_decay']:g}" if cfg.get("ema_decay") else "no EMA",
        f"augmentation {'on' if cfg['augment']['enabled'] else 'off'}",
        f"{cfg['data']['n_input']} input points",
        f"{grid} of the {cfg['model']['grid_size'] ** 2} folding offsets a step"
        if grid
        else "every folding offset",
        "from scratch" if not cfg.get("init_from") else f"from {cfg['init_from']}",
    ]
    return "; ".join(parts)


def plot(records: dict[str, dict], path: pathlib.Path, title: str) -> pathlib.Path:
    """Every model's validation EMD x10 against samples seen, the flattening window shaded
    where a model is still improving."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for model, r in records.items():
        xs = [p["samples"] for p in r["curve"]]
        ys = [p["emd_x10"] for p in r["curve"]]
        still = "" if r["flattening"]["flat"] else " (still improving)"
        ax.plot(xs, ys, "o-", ms=3, label=f"{registry.LABELS[model]}{still}")
    ax.set(xlabel="samples seen", ylabel="validation EMD x10", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return path


def _hms(seconds: float) -> str:
    m = int(round(seconds / 60))
    return f"{m // 60} h {m % 60:02d} min" if m >= 60 else f"{m} min"


def table(records: dict[str, dict]) -> str:
    rows = []
    for model, r in records.items():
        f = r["flattening"]
        rows.append(
            [
                registry.LABELS[model],
                r["samples"],
                r["steps"],
                _hms(r["wall_s"]),
                f"{f['emd_from']:.3f} (step {f['from_step']})",
                f"{f['emd_to']:.3f} (step {f['to_step']})",
                f"{100 * f['improvement']:+.1f} %",
                "flat" if f["flat"] else "**still improving**",
            ]
        )
    return output.markdown_table(
        [
            "Model",
            "Samples",
            "Steps",
            "Wall",
            "Val. EMD x10 at 80 %",
            "Final",
            "Improvement, last 20 %",
            "Verdict",
        ],
        rows,
    )


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("curves", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    models = [m for m in ED_MODELS if m in registry.parse_models(args.models)]
    if not models:
        raise ValueError(f"--models {args.models!r} names none of the encoder-decoders {ED_MODELS}")
    records, imported = {}, []
    for model in models:
        workdir = registry.ensure_ed(runs, DECODER.get(model, model), not args.no_train)
        if "imported_from" in json.loads((workdir / "summary.json").read_text()):
            imported.append(f"{registry.LABELS[model]} ({workdir})")  # shipped weights, no log
            continue
        records[model] = run_record(workdir)
    if not records:
        raise ValueError(f"no run trained in {runs.root} among {models}: no curve to read")
    models = list(records)
    first = json.loads((pathlib.Path(records[models[0]]["workdir"]) / "config.json").read_text())
    fig = plot(records, out / FIGURE, f"Validation EMD of the tables' models (`{args.config}`)")
    budget = {m: r["samples"] for m, r in records.items()}
    still = [registry.LABELS[m] for m, r in records.items() if not r["flattening"]["flat"]]
    notes = [
        f"Preset `{args.config}`; the recipe (from {records[models[0]]['workdir']}'s config): "
        f"{recipe(first)}.",
        f"Validation: {first['n_val']} shapes of the validation split, EMD x10 exact on "
        f"{first['eval_points']}-point subsets, the better of the raw and EMA parameters.",
        f"Flattening rule: under {100 * FLAT_TOLERANCE:g} % improvement over the last "
        f"{100 * FLAT_WINDOW:g} % of a model's steps. "
        + (f"Still improving: {', '.join(still)}." if still else "Every model has flattened."),
        f"Figure: `{fig.name}`.",
    ]
    if imported:
        notes.append(f"Left out, imported weights with no training log: {', '.join(imported)}.")
    data = {
        "budget": budget,
        "recipe": recipe(first),
        "n_val": first["n_val"],
        "eval_points": first["eval_points"],
        "rule": {"window": FLAT_WINDOW, "tolerance": FLAT_TOLERANCE},
        "runs": records,
    }
    output.write_results(
        out,
        "Training budget and validation curves of the tables' encoder-decoders",
        {"Budget": table(records)},
        data,
        notes,
        settings=settings,
    )
    print((out / "table.md").read_text())
    return data


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    return p.parse_args(argv)


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
