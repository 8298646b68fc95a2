"""Encoder-decoder (N-DPC) training: eq. 1, EMD(coarse, GT_M) + alpha(step) * CD(dense, GT).

`train_and_evaluate(config, workdir)` is the notebook entry point; `python -m dpcgjax.train.ed`
(`make train-ed`) only parses flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
from collections.abc import Iterator
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state

from dpcgjax import config as C
from dpcgjax.completion import complete_batch
from dpcgjax.data.augment import augment_batch
from dpcgjax.data.pcn import PackedSplit, load_packed
from dpcgjax.data.pipeline import batch_iterator
from dpcgjax.data.splits import resolve_data, validation_items
from dpcgjax.evaluation import EvalConfig, evaluate
from dpcgjax.losses.completion import ed_loss
from dpcgjax.models.layers import cpu_has_native_bfloat16
from dpcgjax.train import flags, loop, sharding, trainer
from dpcgjax.train.states import (
    EMATrainState,
    copy_tree,
    create_train_state,
    load_ed,
    selection_score,
)
from dpcgjax.train.states import read_ed_config as read_config
from dpcgjax.weights_format import load_weights, resolve_checkpoint


def alpha_schedule(cfg: C.EDConfig) -> optax.Schedule:
    """The step schedule of alpha in eq. 1 (paper IV-A2: 0.01 -> 0.1 -> 0.5 -> 1.0)."""
    bounds = jnp.asarray(cfg.alpha_boundaries)
    values = jnp.asarray(cfg.alpha_values, jnp.float32)

    def schedule(step):
        return values[jnp.searchsorted(bounds, step, side="right")]

    return schedule


def ema_update(ema, params, decay: float):
    """ema <- decay * ema + (1 - decay) * params, leaf by leaf."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)


def make_train_step(cfg: C.EDConfig, knn_backend: str = "auto"):
    """A pure, jitted `train_step(state, batch) -> (state, metrics)` that donates the state.

    `knn_backend` is the chamfer search's (`chamfer(backend=...)`; "brute" exports for GPUs)."""
    alpha_fn = alpha_schedule(cfg)
    base_key = jax.random.key(cfg.seed)

    @partial(jax.jit, donate_argnums=(0,))
    def train_step(state: train_state.TrainState, batch: dict):
        key = jax.random.fold_in(base_key, state.step)  # resumed runs draw the same keys
        alpha = alpha_fn(state.step)
        grad_fn = jax.grad(ed_loss, has_aux=True)
        grads, metrics = grad_fn(
            state.params,
            state.apply_fn,
            batch,
            alpha,
            key,
            cfg.model.n_coarse,
            knn_backend,
            train_grid_idx(cfg, key),
            cfg.train_emd,
        )
        metrics["grad_norm"] = optax.tree.norm(grads)
        new = state.apply_gradients(grads=grads)
        if cfg.ema_decay is not None:
            new = new.replace(ema_params=ema_update(state.ema_params, new.params, cfg.ema_decay))
        return new, metrics

    return train_step


def train_grid_idx(cfg: C.EDConfig, key: jax.Array) -> jax.Array | None:
    """The step's random `cfg.train_grid` of the g^2 folding offsets (None: fold them all)."""
    if cfg.train_grid is None:
        return None
    gg = cfg.model.grid_size**2
    return jnp.sort(jax.random.choice(jax.random.fold_in(key, 1), gg, (cfg.train_grid,), False))


def batches_from(packed: PackedSplit, cfg: C.EDConfig, start_step: int) -> Iterator[dict]:
    """An endless stream of training batches, deterministic by (seed, step): a resumed run at
    step s sees exactly the batches an uninterrupted run sees from step s."""
    spe = loop.steps_per_epoch(len(packed), cfg.batch_size)
    epoch, start = divmod(start_step, spe)
    step = start_step
    while True:
        for b in batch_iterator(
            packed,
            cfg.batch_size,
            cfg.data.n_input,
            seed=cfg.seed,
            epoch=epoch,
            n_gt=cfg.n_gt,
            start=start,
        ):
            b = augment_batch(b, cfg.augment, np.random.default_rng([cfg.seed, 7, step]))
            step += 1
            yield {"partial": b["partial"], "complete": b["complete"]}
        epoch, start = epoch + 1, 0


def eval_config(cfg: C.EDConfig) -> EvalConfig:
    return EvalConfig(
        n_input=cfg.data.n_input,
        eval_points=cfg.eval_points,
        batch_size=cfg.batch_size,
        seed=cfg.seed,
    )


class EDTask:
    """The encoder-decoder as a `trainer.Task`: eq. 1 on the batches of `batches_from`,
    validated (raw and EMA parameters) on the config's validation items."""

    kind = "ed"
    # the matmuls' precision is the machine's choice: a run may move to one without bfloat16
    extends = ("num_steps", "model.matmul_dtype")
    curves = {
        "train": ["loss", "emd_coarse", "cd_dense"],
        "val": ["emd_x10", "cd_paper_x1e3", "ema_emd_x10", "ema_cd_paper_x1e3"],
    }
    reload_at = None
    read_config = staticmethod(read_config)

    def sidecars(self, cfg: C.EDConfig, workdir: pathlib.Path) -> dict:
        return {}

    def initial_state(self, cfg: C.EDConfig):
        return create_train_state(cfg, jax.random.key(cfg.seed))

    def setup(self, cfg: C.EDConfig, state, start: int) -> trainer.Plan:
        self.cfg = cfg
        root = resolve_data(cfg)
        self.train = load_packed(root, "train")
        self.val_items = validation_items(load_packed(root, "val"), cfg.n_val, cfg.seed)
        self.ecfg = eval_config(cfg)
        self.last = {}  # the loop's evaluation of the final step is the run's final evaluation
        if start == 0 and cfg.init_from:
            state = with_params(state, init_params(cfg.init_from, state.params))
            if cfg.start_step:
                # Continues a planned run: the schedules and batches go on from start_step.
                start = cfg.start_step
                state = state.replace(step=jnp.asarray(start, jnp.int32))
            at = f" at step {start} of {cfg.num_steps}" if start else ""
            print(
                f"[train-ed] new run from the parameters of {cfg.init_from}{at} (fresh optimiser)"
            )
        meta = {"kind": "ed", "config": C.to_dict(cfg), "data_root": str(root)}
        return trainer.Plan(state, start, cfg.num_steps, meta, batch_rows=cfg.batch_size)

    def make_step(self):
        return make_train_step(self.cfg)

    def batches(self, start: int) -> Iterator[dict]:
        return batches_from(self.train, self.cfg, start)

    def evaluate(self, state, step: int) -> tuple[dict, float]:
        m = validate(state, self.cfg, self.val_items, self.ecfg)
        self.last = {"step": step, "metrics": m}
        return m, selection_score(m)

    def postfix(self, m: dict) -> dict:
        return {"loss": f"{m['loss']:.4f}", "alpha": f"{m['alpha']:.2f}"}

    def summary(self, state, wall_s: float) -> dict:
        if self.last.get("step") == int(state.step):
            final = self.last["metrics"]
        else:  # a finished run, re-opened: the loop ran no step
            final = validate(state, self.cfg, self.val_items, self.ecfg)
        return {"step": int(state.step), "wall_s": wall_s, "val": final}


def train_and_evaluate(
    cfg: C.EDConfig, workdir: str | pathlib.Path, time_limit_s: float | None = None
) -> dict:
    """Trains (or resumes) the encoder-decoder in `workdir`; returns the summary (step, wall
    seconds, the final validation metrics). With `time_limit_s`, the run stops (evaluated
    and saved) once that many seconds of training are spent; calling again goes on."""
    return trainer.run(EDTask(), cfg, workdir, time_limit_s=time_limit_s).summary


def init_params(name_or_path: str, like):
    """Parameters to start a new run from: a shipped weights name or .npz file, or a run folder
    (its best checkpoint). They must have the structure and shapes of `like`."""
    path = pathlib.Path(name_or_path)
    if path.is_dir():
        params, _ = load_ed(path)
    else:
        params = load_weights(resolve_checkpoint(name_or_path))[0]
    want = jax.tree.map(lambda a: a.shape, like)
    got = jax.tree.map(lambda a: a.shape, params)
    if want != got:
        raise ValueError(
            f"--init-from {name_or_path}: its parameters are of another model than this config's"
        )
    return jax.tree.map(lambda a, b: jnp.asarray(a, b.dtype), params, like)


def with_params(state, params):
    """`state` with new parameters (and its EMA restarted at them)."""
    state = state.replace(params=params)
    if isinstance(state, EMATrainState):
        return state.replace(ema_params=copy_tree(params))
    return state


def validate(state, cfg: C.EDConfig, val_items, ecfg: EvalConfig) -> dict:
    """Validation metrics of the raw parameters, and of the EMA's under `ema_` names."""
    m = evaluate(predictor(state.params, cfg.model), *val_items, ecfg)
    if isinstance(state, EMATrainState):
        ema = evaluate(predictor(state.ema_params, cfg.model), *val_items, ecfg)
        m.update({f"ema_{k}": v for k, v in ema.items()})
    return m


def predictor(params, model_cfg: C.ModelConfig):
    """A batch of partial clouds [B, N, 3] -> the encoder-decoder's dense completions."""
    return lambda points: complete_batch(params, None, points, model_cfg=model_cfg)["dense"]


# Command-line flags that override one EDConfig field each.
OVERRIDES = (
    flags.Override(
        "--steps",
        "num_steps",
        flags.count(1),
        "override the preset's number of steps (may only grow on resume)",
    ),
    flags.Override(
        "--lr-decay-steps",
        "lr_decay_steps",
        flags.count(1),
        "override where the cosine decay ends (or the staircase period); a new run's setting",
        metavar="N",
    ),
    flags.Override("--lr", "lr", flags.positive, "override the peak learning rate"),
    flags.Override("--batch-size", "batch_size", flags.count(1), "override the batch size"),
    flags.Override(
        "--train-grid",
        "train_grid",
        flags.count(1),
        "training only: fold a random K of the g^2 grid offsets per step (the shipped "
        "model folds all); a new run's setting",
        metavar="K",
    ),
    flags.Override(
        "--init-from",
        "init_from",
        str,
        "start a new run from saved parameters (shipped weights name, .npz, or a run folder), "
        "with a fresh optimiser; ignored when the workdir resumes",
        metavar="NAME_OR_PATH",
    ),
    flags.Override(
        "--start-step",
        "start_step",
        flags.count(0),
        "with --init-from: go on with the preset's plan at step S (the weights' own step), "
        "so its schedules continue instead of restarting",
        metavar="S",
    ),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train-ed", description="Train the DPCG-Net encoder-decoder (N-DPC), eq. 1."
    )
    p.add_argument("--config", default="cpu", choices=sorted(C.PRESETS))
    flags.add_run_flags(p, "runs/ed-<config>")
    p.add_argument(
        "--data",
        default=None,
        help="dataset root in PCN layout (default: the embedded synthetic set)",
    )
    p.add_argument(
        "--decoder",
        default=None,
        choices=C.DECODERS,
        help="train a baseline decoder instead of N-DPC",
    )
    p.add_argument(
        "--alpha",
        type=flags.positive,
        default=None,
        help="a constant eq. 1 alpha (the dense CD's weight) instead of the preset's schedule; "
        "a new run's setting",
    )
    p.add_argument(
        "--mask-prob",
        type=float,
        default=None,
        metavar="P",
        help="with augmentation: replace each training partial, with probability P, by its "
        "truth without 30-85 %% of the points nearest a random one (the masking test's kind of "
        "input); a new run's setting",
    )
    flags.add_matmul_dtype(p, "; may change on resume")
    flags.add_overrides(p, OVERRIDES)
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def config_from_args(
    args: argparse.Namespace, parser: argparse.ArgumentParser | None = None
) -> C.EDConfig:
    """The preset with the command line's overrides (a value the config refuses: one line
    through `parser`)."""
    cfg, _ = C.preset(args.config)
    extra = {}
    if args.data is not None:  # absolute: a GAN run started elsewhere finds the same data
        root = str(pathlib.Path(args.data).absolute())
        extra["data"] = dataclasses.replace(cfg.data, root=root)
    if args.decoder is not None:
        from dpcgjax.models.baselines import with_decoder

        extra["model"] = with_decoder(cfg.model, args.decoder)
    if args.matmul_dtype is not None:
        model = extra.get("model", cfg.model)
        extra["model"] = dataclasses.replace(model, matmul_dtype=args.matmul_dtype)
    if args.alpha is not None:
        extra.update(alpha_boundaries=(), alpha_values=(args.alpha,))
    if args.mask_prob is not None:
        if not cfg.augment.enabled:
            _refuse(parser, f"--mask-prob: preset {cfg.name!r} trains without augmentation")
        try:
            extra["augment"] = dataclasses.replace(cfg.augment, mask_prob=args.mask_prob)
        except ValueError as e:
            _refuse(parser, f"--mask-prob: {e}")
    return flags.apply_overrides(cfg, args, OVERRIDES, parser, **extra)


def _refuse(parser: argparse.ArgumentParser | None, message: str):
    if parser is None:
        raise ValueError(message)
    parser.error(message)


def bfloat16_is_emulated(matmul_dtype: str) -> bool:
    """Whether `matmul_dtype` asks for bfloat16 on a CPU known to lack it."""
    return (
        matmul_dtype == "bfloat16"
        and jax.default_backend() == "cpu"
        and cpu_has_native_bfloat16() is False
    )


def main(argv=None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    cfg = config_from_args(args, parser)
    sharding.initialize(args.distributed)
    workdir = args.workdir or f"runs/ed-{args.config}"
    if bfloat16_is_emulated(cfg.model.matmul_dtype):
        print(
            "warning: this CPU has no native bfloat16 (AVX-512 BF16 or AMX), so bfloat16 "
            "matmuls run slower than float32 here; --matmul-dtype float32 is faster",
            file=sys.stderr,
        )

    summary = trainer.command(
        "train-ed", workdir, lambda: train_and_evaluate(cfg, workdir, flags.time_limit_s(args))
    )
    v = summary["val"]
    done = "stopped" if "stopped" in summary else "done"
    print(
        f"{done}: {workdir}  step {summary['step']}/{cfg.num_steps}  val EMD x10 "
        f"{v['emd_x10']:.4f}  CD(paper) x1e3 {v['cd_paper_x1e3']:.3f}"
    )


if __name__ == "__main__":
    main()
