"""Which runs hold which model, training the missing ones, completing the evaluation items,
and the command line every experiment shares.

Every model is trained by the same two pipelines (`dpcgjax.train.ed`, `dpcgjax.train.gan`)
with a config switch, and every completion goes through `dpcgjax.completion.complete_batch`
in fixed-size batches (`dpcgjax.completion.map_batches`). The tables and result files are
`experiments.output`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dpcgjax import config as C
from dpcgjax.completion import complete_batch, map_batches
from dpcgjax.data.pipeline import resample
from dpcgjax.evaluation import MASK_METHODS
from dpcgjax.train import loop, trainer

# The paper's rows, in its order (Tables I-III, VII).
MODELS = ("fc", "folding", "topnet", "pcn", "ned", "dpcg")
LABELS = {
    "fc": "FC",
    "folding": "Folding",
    "topnet": "TopNet",
    "pcn": "PCN",
    "ned": "N-DPC",
    "dpcg": "DPCG-Net (ours)",
}
RATIOS = (0.3, 0.5, 0.6, 0.8)
GRID_DECODERS = ("ndpc", "pcn")  # the decoders that fold a g x g grid per coarse point


@dataclass(frozen=True)
class Runs:
    """Where the runs of a preset live: `runs/ed-<preset>[-<decoder>]` and
    `runs/gan-<preset>[-<variant>]`."""

    preset: str = "cpu"
    root: pathlib.Path = pathlib.Path("runs")
    data: str | None = None  # dataset root; None = the embedded synthetic set
    baseline_steps: int | None = None  # override the ED steps for baselines (None: same as N-DPC)
    # the matmuls' precision, a compute setting (None: the preset's; float32 where the CPU
    # has no native bfloat16)
    matmul_dtype: str | None = None

    def ed_dir(self, decoder: str = "ndpc") -> pathlib.Path:
        if decoder == "ndpc":
            return self.root / f"ed-{self.preset}"
        # a baseline trained for other than the preset's steps never shares a folder with its run
        steps = C.preset(self.preset)[0].num_steps
        suffix = "" if self.baseline_steps in (None, steps) else f"-s{self.baseline_steps}"
        return self.root / f"ed-{self.preset}-{decoder}{suffix}"

    def gan_dir(
        self,
        feature_loss: str = "l1",
        chunk: int | None = None,
        epochs: int | None = None,
        seed: int | None = None,
    ) -> pathlib.Path:
        _, gan_cfg = C.preset(self.preset)
        default_chunk = gan_cfg.chunk
        # a shortened (or lengthened) retrain never shares a folder with the preset's run
        suffix = "" if epochs in (None, gan_cfg.epochs) else f"-e{epochs}"
        seeded = "" if seed in (None, gan_cfg.seed) else f"-seed{seed}"
        if feature_loss == "l1" and chunk in (None, default_chunk) and not suffix:
            return self.root / f"gan-{self.preset}{seeded}"
        d = default_chunk if chunk is None else chunk
        return self.root / f"gan-{self.preset}-{feature_loss}-d{d}{suffix}{seeded}"

    def ed_config(self, decoder: str = "ndpc") -> C.EDConfig:
        from dpcgjax.models.baselines import with_decoder

        cfg, _ = C.preset(self.preset)
        if self.data:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=self.data))
        if decoder != "ndpc":
            # The preset's recipe, less the folding-offset subset where a decoder folds no
            # per-point grid (fc, folding, topnet); the bfloat16 matmuls and the EMA apply to all.
            grid = cfg.train_grid if decoder in GRID_DECODERS else None
            model = with_decoder(cfg.model, decoder)
            cfg = dataclasses.replace(cfg, model=model, train_grid=grid)
            if self.baseline_steps:
                cfg = dataclasses.replace(cfg, num_steps=self.baseline_steps)
        return C.with_matmul_dtype(cfg, self.matmul_dtype)

    def data_root(self) -> pathlib.Path:
        """The dataset the runs train on (the embedded synthetic set built first if absent)."""
        from dpcgjax.train.ed import resolve_data

        return resolve_data(self.ed_config())


def import_shipped(runs: Runs) -> bool:
    """Where the preset has shipped weights and neither of its N-DPC / DPCG-Net runs exists (and
    the data is the embedded set they were trained on), writes them as those runs instead of
    training ~45 minutes. True when the runs now hold the shipped weights."""
    from dpcgjax.runs import weights_to_runs
    from dpcgjax.weights_format import WEIGHTS_DIR

    weights = WEIGHTS_DIR / f"{runs.preset}.npz"
    ed_dir, gan_dir = runs.ed_dir(), runs.gan_dir()
    if (ed_dir / "summary.json").exists() and (gan_dir / "summary.json").exists():
        return "imported_from" in json.loads((ed_dir / "summary.json").read_text())
    if (
        runs.data
        or not weights.exists()
        or loop.has_checkpoint(ed_dir)
        or loop.has_checkpoint(gan_dir)
    ):
        return False
    print(
        f"[experiments] using the shipped weights {weights} as {ed_dir} and {gan_dir} "
        f"(delete both folders and run `make train-gan CONFIG={runs.preset}` to train your own)"
    )
    weights_to_runs(weights, ed_dir, gan_dir)
    return True


def ensure_ed(runs: Runs, decoder: str = "ndpc", train_missing: bool = True) -> pathlib.Path:
    """The workdir of a finished ED run of `decoder`, training (or resuming) it if needed."""
    from dpcgjax.train import ed

    workdir = runs.ed_dir(decoder)
    if decoder == "ndpc" and import_shipped(runs):
        return workdir
    if not trainer.finished(workdir):
        if not train_missing:
            raise FileNotFoundError(
                f"no finished run in {workdir}; train it with `python -m dpcgjax.train.ed --config "
                f"{runs.preset}"
                + (f" --decoder {decoder}" if decoder != "ndpc" else "")
                + f" --workdir {workdir}`"
            )
        print(f"[experiments] training {decoder} in {workdir}")
        ed.train_and_evaluate(runs.ed_config(decoder), workdir)
    return workdir


def ensure_gan(
    runs: Runs,
    feature_loss: str = "l1",
    chunk: int | None = None,
    train_missing: bool = True,
    epochs: int | None = None,
    seed: int | None = None,
) -> pathlib.Path:
    """The workdir of a finished GAN run (feature loss, chunk d, epochs, seed; None = the
    preset's), training it (and the N-DPC encoder-decoder it freezes) if needed."""
    from dpcgjax.train import gan

    workdir = runs.gan_dir(feature_loss, chunk, epochs, seed)
    if workdir == runs.gan_dir() and import_shipped(runs):
        return workdir
    if not trainer.finished(workdir):
        ed_dir = ensure_ed(runs, "ndpc", train_missing)
        _, cfg = C.preset(runs.preset)
        if not train_missing:
            raise FileNotFoundError(
                f"no finished GAN run in {workdir}; "
                + gan_command(
                    runs,
                    workdir,
                    ed_dir,
                    cfg,
                    feature_loss=feature_loss,
                    chunk=chunk,
                    epochs=epochs,
                    seed=seed,
                )
            )
        cfg = dataclasses.replace(
            cfg,
            feature_loss=feature_loss,
            chunk=cfg.chunk if chunk is None else chunk,
            epochs=cfg.epochs if epochs is None else epochs,
            seed=cfg.seed if seed is None else seed,
        )
        print(
            f"[experiments] training the GAN ({feature_loss}, d={cfg.chunk}, {cfg.epochs} epochs, "
            f"seed {cfg.seed}) in {workdir}"
        )
        gan.train_and_evaluate(cfg, workdir, ed_dir, runs.data)
    return workdir


def gan_command(runs: Runs, workdir, ed_dir, preset_cfg, **want) -> str:
    """How to train the GAN run of `workdir` by hand (the command that writes that folder)."""
    feature_loss, chunk, epochs, seed = (
        want.get(k) for k in ("feature_loss", "chunk", "epochs", "seed")
    )
    if seed not in (None, preset_cfg.seed):
        return "run the experiment without --no-train to train it (the GAN command has no --seed)"
    cmd = f"python -m dpcgjax.train.gan --config {runs.preset}"
    if feature_loss not in (None, preset_cfg.feature_loss):
        cmd += f" --feature-loss {feature_loss}"
    if chunk not in (None, preset_cfg.chunk):
        cmd += f" --chunk {chunk}"
    if epochs not in (None, preset_cfg.epochs):
        cmd += f" --epochs {epochs}"
    if runs.data:
        cmd += f" --data {runs.data}"
    return f"train it with `{cmd} --ed-workdir {ed_dir} --workdir {workdir}`"


def predictor(
    runs: Runs, model: str, train_missing: bool = True, gan_dir: pathlib.Path | None = None
) -> tuple[Callable, int]:
    """(predict [B, n_input, 3] -> dense [B, K, 3], n_input) for one of MODELS."""
    from dpcgjax.runs import load_ed, load_gan

    decoder = {"ned": "ndpc", "dpcg": "ndpc"}.get(model, model)
    ed_params, ed_cfg = load_ed(ensure_ed(runs, decoder, train_missing))
    g_params, gan_cfg = None, None
    if model == "dpcg":
        g_params, gan_cfg = load_gan(
            gan_dir or ensure_gan(runs, train_missing=train_missing), ed_cfg.model.gfv_dim
        )

    def predict(points):
        return complete_batch(ed_params, g_params, points, model_cfg=ed_cfg.model, gan_cfg=gan_cfg)[
            "dense"
        ]

    return predict, ed_cfg.data.n_input


def parse_models(text: str) -> list[str]:
    """`"ned,dpcg"` -> `["ned", "dpcg"]`, checked against LABELS (ValueError names the bad ones)."""
    models = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in models if m not in LABELS]
    if bad or not models:
        raise ValueError(
            f"--models: unknown model(s) {bad or text!r}; expected a comma-separated subset of "
            f"{','.join(LABELS)}"
        )
    return models


def complete_all(
    predict: Callable,
    clouds: Sequence[np.ndarray],
    n_input: int,
    batch_size: int = 8,
    seed: int = 0,
) -> np.ndarray:
    """Completes variable-size clouds [K_i, 3] -> dense [K, N, 3] through `predict` (from
    `predictor`): each resampled to `n_input` (one rng from `seed`, in order), then in
    fixed-size batches so it compiles once."""
    if len(clouds) == 0:
        raise ValueError("complete_all: no clouds to complete; expected at least one [N, 3] array")
    rng = np.random.default_rng(seed)
    inputs = np.stack([resample(np.asarray(c, np.float32), n_input, rng) for c in clouds])
    return map_batches(predict, inputs.astype(np.float32), batch_size)


def first_per_category(
    predict: Callable, partials: Sequence[np.ndarray], labels: np.ndarray, n_input: int
) -> dict[int, np.ndarray]:
    """{item index: dense completion [N, 3]} of the first item of each category (the figures'
    rows), completed in one batch."""
    idx = [int(np.flatnonzero(labels == c)[0]) for c in np.unique(labels)]
    dense = complete_all(predict, [partials[i] for i in idx], n_input, batch_size=len(idx))
    return dict(zip(idx, dense))


def test_items(root: str | pathlib.Path, n_per_category: int | None = None):
    """(depth partials (view 0) [K_i, 3] each, completes [M, G, 3], labels [M]) of the test
    split of the dataset at `root` (`Runs.data_root()` for an experiment's runs)."""
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.train.ed import validation_items

    packed = load_packed(root, "test")
    n = None if n_per_category is None else n_per_category * len(set(packed.labels.tolist()))
    partials, completes, labels = validation_items(packed, n)
    return partials, completes, labels


# ---------------------------------------------------------------------------------------------
# The command line every experiment shares.


def base_parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument(
        "--config",
        default="cpu",
        choices=sorted(C.PRESETS),
        help="preset of the runs to use (or train)",
    )
    p.add_argument("--runs", default="runs", help="folder of the training runs")
    p.add_argument(
        "--data",
        default=None,
        help="dataset root in PCN layout (default: the embedded synthetic set)",
    )
    p.add_argument("--out", default="results", help="results folder")
    p.add_argument(
        "--models", default=",".join(MODELS), help="comma-separated subset of " + ",".join(LABELS)
    )
    p.add_argument(
        "--per-category",
        type=loop.positive_int,
        default=None,
        help="test shapes per category (default: all)",
    )
    p.add_argument("--no-train", action="store_true", help="fail instead of training missing runs")
    p.add_argument(
        "--baseline-steps",
        type=loop.positive_int,
        default=None,
        help="ED steps for the baseline decoders",
    )
    return p


NOT_SETTINGS = ("out", "no_train")  # options that do not change an experiment's numbers


def settings(args: argparse.Namespace) -> dict:
    """What an experiment's results depend on: its parsed command line, less `NOT_SETTINGS`,
    with the model list and ratios normalised (`experiments.output.check_settings` compares
    them with the results already in its folder)."""
    found = {k: v for k, v in sorted(vars(args).items()) if k not in NOT_SETTINGS}
    if isinstance(found.get("models"), str):
        found["models"] = parse_models(found["models"])
    if isinstance(found.get("ratios"), str):
        found["ratios"] = parse_ratios(found["ratios"])
    return found


def add_scoring_args(
    p: argparse.ArgumentParser, eval_points: bool = True
) -> argparse.ArgumentParser:
    """`--eval-points` (EMD subset size) and `--seed` (resampling, subsets, masks), shared by
    the experiments."""
    if eval_points:
        p.add_argument(
            "--eval-points",
            type=loop.positive_int,
            default=2048,
            help="EMD on random subsets of this size",
        )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the input resampling, EMD subsets and masks"
    )
    return p


def add_masking_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """`--ratios` and `--method` of the masking test (paper IV-B), shared by the experiments."""
    p.add_argument(
        "--ratios",
        default=",".join(str(r) for r in RATIOS),
        help="missing ratios, comma-separated fractions in (0, 1)",
    )
    p.add_argument(
        "--method",
        default="nearest",
        choices=sorted(MASK_METHODS),
        help="remove the points nearest a random point, or nearest a random viewpoint",
    )
    return p


def parse_ratios(text: str) -> list[float]:
    """`"0.3,0.5"` -> `[0.3, 0.5]`; ValueError unless every ratio is a fraction in (0, 1)."""
    try:
        ratios = [float(r) for r in text.split(",")]
    except ValueError:
        ratios = []
    if not ratios or not all(0 < r < 1 for r in ratios):
        raise ValueError(
            f"--ratios must be comma-separated fractions in (0, 1), e.g. 0.3,0.5; got {text!r}"
        )
    return ratios


def runs_from(args) -> Runs:
    return Runs(
        preset=args.config,
        root=pathlib.Path(args.runs),
        data=args.data,
        baseline_steps=args.baseline_steps,
        matmul_dtype=getattr(args, "matmul_dtype", None),
    )


def cli(run: Callable, build_args: Callable, argv=None):
    """An experiment's `main`: a user's mistake (a missing run, a bad option) is one line."""
    return loop.cli(lambda: run(build_args(argv)), errors=(FileNotFoundError, ValueError))
