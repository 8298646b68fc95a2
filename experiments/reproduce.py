"""Every table of the paper's section IV in one go, and `results/REPORT.md` beside the paper's.

    python -m experiments.reproduce [--config cpu] [--epochs E] [--kitti DIR]   (= make reproduce)

Runs curves (each encoder-decoder's samples, wall time and validation curve, and whether it
has flattened), masking_sweep (Tables II, III, Fig. 5), categories (Table I), kitti_registration
(Table IV, Fig. 7), ablation (Tables V, VI) and classification (Table VII, Fig. 8) on the same
preset and runs (missing runs are trained on demand; `experiments.train_all` trains them all
beforehand), then writes the report into `--out` (default `results` for `cpu`, the committed
report, and `results/<preset>` for any other preset): each table with
our number and the paper's side by side, and one line per table saying whether the paper's
qualitative claim holds here, computed from the numbers. `--full-resolution` also scores
N-DPC and DPCG-Net on the full 16384-point clouds in Tables I-III, Table IV's completion
fidelity, and DPCG-Net's retrained variants of Tables V-VI (`experiments.full_resolution`;
hours on 2 cores), and the report shows those rows and claims wherever they have been scored.
`--report-only` rewrites the report from the experiments' `results.json` files without running
anything.
"""

from __future__ import annotations

import importlib
import pathlib

from tqdm.auto import tqdm

from dpcgjax.train import loop
from experiments import output, registry
from experiments.claims import claims
from experiments.findings import CURVES, EXPERIMENTS, load_results, ours
from experiments.report import write_report


def experiment_argv(args, name: str) -> list[str]:
    """The command line that `name.build_args` gets from reproduce's arguments."""
    argv = [
        "--config",
        args.config,
        "--runs",
        args.runs,
        "--out",
        args.out,
        "--models",
        args.models,
    ]
    if args.data:
        argv += ["--data", args.data]
    if args.per_category:
        argv += ["--per-category", str(args.per_category)]
    if args.no_train:
        argv.append("--no-train")
    if args.baseline_steps:
        argv += ["--baseline-steps", str(args.baseline_steps)]
    if name == CURVES:  # it reads the runs: no scoring options
        return argv
    argv += ["--seed", str(args.seed)]
    if name != "classification":
        argv += ["--eval-points", str(args.eval_points)]
    if name == "kitti_registration":
        models = [
            m for m in registry.parse_models(args.models) if m in ("ned", "dpcg")
        ] or registry.parse_models(args.models)
        argv[argv.index("--models") + 1] = ",".join(models)
        if args.kitti:
            argv += ["--kitti", args.kitti]
    if name in ("masking_sweep", "classification") and args.ratios:
        argv += ["--ratios", args.ratios]
    if name == "ablation":
        argv += ["--epochs", str(args.epochs)] if args.epochs is not None else []
        argv += ["--losses", args.losses] if args.losses else []
        argv += ["--chunks", args.chunks] if args.chunks else []
    return argv


def full_argv(args) -> list[str]:
    """`experiments.full_resolution`'s command line from reproduce's arguments: N-DPC and
    DPCG-Net (of those asked for) on Table I's inputs and each of Table II's ratios."""
    models = [m for m in registry.parse_models(args.models) if m in ("ned", "dpcg")]
    ratios = registry.parse_ratios(args.ratios) if args.ratios else list(registry.RATIOS)
    conditions = ["depth"] + [f"mask{int(round(100 * r))}" for r in ratios]
    argv = experiment_argv(args, "categories")
    argv[argv.index("--models") + 1] = ",".join(models)
    argv += ["--kitti", args.kitti] if args.kitti else []
    return argv + [
        "--conditions",
        ",".join(conditions + ["kitti"]),
        "--variants",
        full_variants(args),
    ]


def full_variants(args) -> str:
    """The ablation's variants (as `--losses` / `--chunks` ask) for `full_resolution`; none
    where `--epochs` shortens the retrains (the full rows are of the preset's runs)."""
    from experiments.full_resolution import preset_variants

    if args.epochs is not None:
        return ""
    losses = args.losses.split(",") if args.losses else None
    chunks = [int(d) for d in args.chunks.split(",")] if args.chunks else None
    return ",".join(preset_variants(args.config, losses, chunks))


def run(args) -> dict:
    out = pathlib.Path(args.out)
    output.check_preset(out, args.config)  # the report never mixes presets, nor relabels one
    if not args.report_only:
        # the encoder-decoders' budget first: it trains the missing ones, and says at once
        # whether they have flattened
        for name in tqdm((CURVES, *EXPERIMENTS), desc="experiments"):
            module = importlib.import_module(f"experiments.{name}")
            module.run(module.build_args(experiment_argv(args, name)))
        if args.full_resolution:
            from experiments import full_resolution

            full_resolution.run(full_resolution.build_args(full_argv(args)))
    path = write_report(out, args.config)
    print(path.read_text())
    return {"report": str(path), "claims": claims(ours(load_results(out)))}


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    p.add_argument(
        "--epochs",
        type=loop.positive_int,
        default=None,
        help="GAN epochs of the ablation's retrains (default: the preset's)",
    )
    p.add_argument(
        "--losses", default=None, help="ablation: feature losses of Table V (default none,l1,l2)"
    )
    p.add_argument(
        "--chunks",
        default=None,
        help="ablation: d values of Table VI (default: half, the preset's, twice)",
    )
    p.add_argument(
        "--ratios",
        default=None,
        help="missing ratios of Tables II and VII (default 0.3,0.5,0.6,0.8)",
    )
    p.add_argument(
        "--kitti",
        default=None,
        help="a real KITTI folder in PCN's layout (default: the synthetic set)",
    )
    registry.add_scoring_args(p)
    p.add_argument(
        "--report-only",
        action="store_true",
        help="only rewrite REPORT.md from the existing results",
    )
    p.add_argument(
        "--full-resolution",
        action="store_true",
        help="also score the tables' EMD at 16384 points: N-DPC and DPCG-Net in Tables I-IV, "
        "DPCG-Net's variants in V-VI (hours on 2 cores)",
    )
    p.set_defaults(out=None)
    args = p.parse_args(argv)
    args.out = args.out or default_out(args.config)
    registry.parse_models(args.models)  # fail before hours of work, not after
    return args


def default_out(preset: str) -> str:
    """Where a preset's results go unless `--out` says: `results` for `cpu` (the committed
    report), `results/<preset>` for any other, so no other preset's run meets the committed
    results (which `experiments.output` would refuse)."""
    return "results" if preset == "cpu" else f"results/{preset}"


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
