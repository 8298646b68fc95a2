"""Tables V and VI: DPCG-Net retrained without the feature loss, with L2 instead of L1, and
with discriminator chunk sizes d of half and twice the preset's (paper IV-D).

    python -m experiments.ablation [--config cpu] [--epochs E]

Every variant is the GAN of `--config` on the same frozen N-DPC encoder-decoder, changed in
one field (`feature_loss` or `chunk`); the (L1, default d) variant is the default DPCG-Net run,
shared by both tables. Scored by EMD x10 on the depth partials of the test split and on
80 %-masked ground truths. `--epochs` shortens the retrains; the default run is then retrained
at the same length too, so the variants stay comparable (the notes say so).
"""

from __future__ import annotations

from tqdm.auto import tqdm

from dpcgjax import config as C
from dpcgjax.evaluation import EvalConfig, emd_protocol, evaluate, masked_inputs
from dpcgjax.train import loop
from experiments import output, registry

LOSS_COLUMN = {"none": "No", "l1": "With-L1", "l2": "With-L2"}
LOSS_NAME = {"none": "no feature loss", "l1": "L1 feature loss", "l2": "L2 feature loss"}
CONDITIONS = ("depth", "mask80")  # the inputs every retrain is scored on


def inputs_of(partials, completes, seed: int) -> dict:
    """{condition: inputs}: the depth partials and the ground truths 80 % masked."""
    return {"depth": partials, "mask80": masked_inputs(completes, 0.8, seed=seed)}


def score_gan(runs, workdir, inputs: dict, completes, labels, args, desc: str) -> dict:
    """{condition: EMD x10} of DPCG-Net with the GAN of `workdir`, as Tables V and VI score it."""
    predict, n_input = registry.predictor(
        runs, "dpcg", train_missing=not args.no_train, gan_dir=workdir
    )
    ecfg = EvalConfig(n_input=n_input, eval_points=args.eval_points, batch_size=8, seed=args.seed)
    return {
        name: evaluate(predict, x, completes, labels, ecfg, desc=f"{desc} {name}")["emd_x10"]
        for name, x in inputs.items()
    }


def variant_key(loss: str, d: int) -> str:
    """A retrain's key in the results (and `full_resolution --variants`): "none-d128"."""
    return f"{loss}-d{d}"


def variants(losses, chunks, default_chunk: int) -> list[tuple[str, int]]:
    """The distinct (feature_loss, d) runs of both tables, Table V's first."""
    out = [(loss, default_chunk) for loss in losses] + [("l1", d) for d in chunks]
    return list(dict.fromkeys(out))


def check_chunks(chunks, gfv_dim: int, option: str = "--chunks") -> None:
    bad = [d for d in chunks if d < 1 or gfv_dim % d]
    if bad:
        raise ValueError(
            f"{option} {bad}: the discriminator's d must divide the GFV size {gfv_dim} "
            f"(e.g. {gfv_dim // 8},{gfv_dim // 4},{gfv_dim // 2})"
        )


def run(args) -> dict:
    settings = registry.settings(args)
    out = output.out_dir("ablation", args.out, settings)  # refused here, before any work
    runs = registry.runs_from(args)
    ed_cfg, gan_cfg = C.preset(args.config)
    losses = _split(args.losses, str)
    chunks = _split(args.chunks, int) if args.chunks else default_chunks(gan_cfg.chunk)
    bad = [x for x in losses if x not in C.FEATURE_LOSSES]
    if bad:
        raise ValueError(
            f"--losses {bad}: expected a comma-separated subset of {','.join(C.FEATURE_LOSSES)}"
        )
    check_chunks(chunks, ed_cfg.model.gfv_dim)
    partials, completes, labels = registry.test_items(runs.data_root(), args.per_category)
    inputs = inputs_of(partials, completes, args.seed)
    results: dict = {}
    for loss, d in tqdm(variants(losses, chunks, gan_cfg.chunk), desc="ablation runs"):
        workdir = registry.ensure_gan(
            runs, loss, d, train_missing=not args.no_train, epochs=args.epochs
        )
        results[variant_key(loss, d)] = {
            "feature_loss": loss,
            "chunk": d,
            "workdir": str(workdir),
        } | score_gan(runs, workdir, inputs, completes, labels, args, f"{loss} d={d}")
    tables = _tables(results, losses, chunks, gan_cfg.chunk)
    epochs = args.epochs or gan_cfg.epochs
    notes = [
        "EMD x10 on the test split of the "
        f"{'embedded synthetic benchmark' if args.data is None else args.data}, "
        f"{len(labels)} shapes; `depth`: depth view 0, `80% Missing`: masked ground truths (seed "
        f"{args.seed}).",
        f"GAN preset `{args.config}` (d = {gan_cfg.chunk} by default, GFV size "
        f"{ed_cfg.model.gfv_dim}); "
        + (
            f"every variant, the default one included, retrained for {epochs} epochs (`--epochs`; "
            f"the preset has {gan_cfg.epochs})."
            if epochs != gan_cfg.epochs
            else f"{epochs} epochs each; (L1, d={gan_cfg.chunk}) is the default DPCG-Net run."
        ),
    ]
    data = {
        "losses": losses,
        "chunks": chunks,
        "default_chunk": gan_cfg.chunk,
        "epochs": epochs,
        "results": results,
        "emd": emd_protocol(args.eval_points),
    }
    output.write_results(
        out,
        "Ablation of the feature loss and of d (paper Tables V and VI)",
        tables,
        data,
        notes,
        settings=settings,
    )
    print((out / "table.md").read_text())
    return data


def _tables(results, losses, chunks, default_chunk) -> dict:
    rows = (("Depth", "depth"), ("80% Missing", "mask80"))
    t5 = output.markdown_table(
        ["EMD (x10)"] + [LOSS_COLUMN[x] for x in losses],
        [
            [label] + [results[variant_key(x, default_chunk)][key] for x in losses]
            for label, key in rows
        ],
        ".4f",
    )
    t6 = output.markdown_table(
        ["EMD (x10)"] + [f"d={d}" for d in chunks],
        [[label] + [results[variant_key("l1", d)][key] for d in chunks] for label, key in rows],
        ".4f",
    )
    return {"Table V: feature loss of G": t5, "Table VI: chunk size d of D": t6}


def default_chunks(chunk: int) -> list[int]:
    """The paper's 64/128/256 around its 128: half, the preset's d, twice."""
    return [chunk // 2, chunk, chunk * 2]


def _split(text: str, kind) -> list:
    try:
        values = [kind(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values:
        raise ValueError(f"expected a comma-separated list of {kind.__name__} values, got {text!r}")
    return values


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    p.add_argument("--losses", default=",".join(LOSS_COLUMN), help="feature losses of Table V")
    p.add_argument(
        "--chunks", default=None, help="d values of Table VI (default: half, the preset's, twice)"
    )
    p.add_argument(
        "--epochs",
        type=loop.positive_int,
        default=None,
        help="GAN epochs of every variant (default: the preset's)",
    )
    registry.add_scoring_args(p)
    return p.parse_args(argv)


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
