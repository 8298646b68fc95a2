"""How far a retrain moves the ablation's scores: DPCG-Net's GAN retrained with other seeds.

    python -m experiments.retrain_spread [--config cpu] [--gan-seeds 1] [--per-category 8]

Each seed retrains the default GAN of `--config` (L1 feature loss, the preset's d) on the same
frozen N-DPC encoder-decoder, in runs/gan-<preset>-seed<s>; the preset's own seed is the default
run itself. Every run is scored as `experiments.ablation` scores its variants (EMD x10 on the
depth partials of the test split and on 80 %-masked ground truths), so the spread between seeds
is the yardstick for the differences in Tables V and VI.
"""

from __future__ import annotations

from dpcgjax import config as C
from dpcgjax.evaluation import emd_protocol
from experiments import output, registry
from experiments.ablation import CONDITIONS, inputs_of, score_gan


def spread(values: list[float]) -> float:
    """(max - min) / min of one condition's scores across seeds."""
    return (max(values) - min(values)) / min(values)


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("retrain_spread", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    _, gan_cfg = C.preset(args.config)
    seeds = list(dict.fromkeys([gan_cfg.seed] + args.gan_seeds))
    partials, completes, labels = registry.test_items(runs.data_root(), args.per_category)
    inputs = inputs_of(partials, completes, args.seed)
    results: dict = {}
    for seed in seeds:
        workdir = registry.ensure_gan(runs, seed=seed, train_missing=not args.no_train)
        results[str(seed)] = {"workdir": str(workdir)} | score_gan(
            runs, workdir, inputs, completes, labels, args, f"seed {seed}"
        )
    rows = [[f"seed {s}"] + [results[str(s)][c] for c in CONDITIONS] for s in seeds]
    rows.append(
        ["spread (max - min) / min"]
        + [f"{100 * spread([results[str(s)][c] for s in seeds]):.2f} %" for c in CONDITIONS]
    )
    table = output.markdown_table(["EMD (x10)", "Depth", "80% Missing"], rows, ".4f")
    notes = [
        f"DPCG-Net's GAN (preset `{args.config}`, L1, d = {gan_cfg.chunk}) retrained with each "
        f"seed on the same frozen N-DPC; seed {gan_cfg.seed} is the default run "
        f"(`experiments.ablation`'s With-L1 / d={gan_cfg.chunk} cell).",
        f"Test split, {len(labels)} shapes, scored as the ablation scores its variants "
        f"(input seed {args.seed}).",
    ]
    data = {"seeds": seeds, "results": results, "emd": emd_protocol(args.eval_points)}
    output.write_results(
        out,
        "DPCG-Net retrained with other seeds",
        {"EMD x10 per seed": table},
        data,
        notes,
        settings=settings,
    )
    print((out / "table.md").read_text())
    return data


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--gan-seeds: expected comma-separated seeds >= 0, got {text!r}")
    return seeds


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    p.add_argument("--gan-seeds", default="1", help="GAN seeds to retrain beside the default run")
    registry.add_scoring_args(p)
    args = p.parse_args(argv)
    args.gan_seeds = _seeds(args.gan_seeds)
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
