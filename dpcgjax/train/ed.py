"""Encoder-decoder (N-DPC) training: eq. 1, EMD(coarse, GT_M) + alpha(step) * CD(dense, GT).

`train_and_evaluate(config, workdir)` is the notebook entry point; `python -m dpcgjax.train.ed`
(`make train-ed`) only parses flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
from collections.abc import Iterator
from functools import partial
from typing import Any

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
from dpcgjax.models.autoencoder import AutoEncoder
from dpcgjax.train import loop, sharding
from dpcgjax.weights_format import load_weights, resolve_checkpoint


def alpha_schedule(cfg: C.EDConfig) -> optax.Schedule:
    """The step schedule of alpha in eq. 1 (paper IV-A2: 0.01 -> 0.1 -> 0.5 -> 1.0)."""
    bounds = jnp.asarray(cfg.alpha_boundaries)
    values = jnp.asarray(cfg.alpha_values, jnp.float32)

    def schedule(step):
        return values[jnp.searchsorted(bounds, step, side="right")]

    return schedule


class EMATrainState(train_state.TrainState):
    """A TrainState that also carries an exponential moving average of its parameters."""

    ema_params: Any = None


def ema_update(ema, params, decay: float):
    """ema <- decay * ema + (1 - decay) * params, leaf by leaf."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)


def create_train_state(cfg: C.EDConfig, rng: jax.Array) -> train_state.TrainState:
    """Adam on the schedule of `cfg`; an `EMATrainState` when `cfg.ema_decay` is set."""
    model = AutoEncoder(cfg.model)
    dummy = jnp.zeros((1, cfg.data.n_input, 3), jnp.float32)
    params = model.init(rng, dummy)["params"]
    lr = loop.lr_schedule(
        cfg.lr,
        cfg.lr_decay_steps,
        cfg.lr_decay_rate,
        kind=cfg.lr_kind,
        warmup_steps=cfg.warmup_steps,
        lr_min=cfg.lr_min,
    )
    if cfg.ema_decay is None:
        return train_state.TrainState.create(apply_fn=model.apply, params=params, tx=optax.adam(lr))
    return EMATrainState.create(
        apply_fn=model.apply, params=params, tx=optax.adam(lr), ema_params=_copy(params)
    )


def _copy(tree):
    # Separate buffers: the train step donates the state, and a buffer cannot be donated twice.
    return jax.tree.map(jnp.copy, tree)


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


def train_and_evaluate(
    cfg: C.EDConfig, workdir: str | pathlib.Path, time_limit_s: float | None = None
) -> dict:
    """Trains (or resumes) the encoder-decoder in `workdir`; returns the summary (step, wall
    seconds, the final validation metrics). With `time_limit_s`, the run stops (evaluated
    and saved) once that many seconds of training are spent; calling again goes on."""
    workdir = pathlib.Path(workdir)
    run = loop.open_run(
        workdir,
        cfg,
        create_train_state(cfg, jax.random.key(cfg.seed)),
        read_config=read_config,
        extends=("num_steps",),
        desc="train-ed",
    )
    ckpts, start, log = run.ckpts, run.start, run.log
    root = resolve_data(cfg)
    train = load_packed(root, "train")
    val = load_packed(root, "val")
    val_items = validation_items(val, cfg.n_val, cfg.seed)

    mesh = sharding.data_mesh()
    sharding.check_batch_size(cfg.batch_size, mesh)
    state = run.state
    if start == 0 and cfg.init_from:
        state = with_params(state, init_params(cfg.init_from, state.params))
        if cfg.start_step:
            # Continues a planned run: the schedules and batches go on from start_step.
            start = cfg.start_step
            state = state.replace(step=jnp.asarray(start, jnp.int32))
        at = f" at step {start} of {cfg.num_steps}" if start else ""
        print(f"[train-ed] new run from the parameters of {cfg.init_from}{at} (fresh optimiser)")
    state = sharding.replicate(state, mesh)
    meta = {"kind": "ed", "config": C.to_dict(cfg), "data_root": str(root)}

    step_fn = make_train_step(cfg)
    ecfg = eval_config(cfg)

    last = {}  # the loop's evaluation of the final step is the run's final evaluation

    def do_eval(s, step):
        m = validate(s, cfg, val_items, ecfg)
        last.update(step=step, metrics=m)
        return m, selection_score(m)

    spec = loop.LoopSpec(
        num_steps=cfg.num_steps,
        batch_size=cfg.batch_size,
        ckpt_every=cfg.ckpt_every,
        eval_every=cfg.eval_every,
        meta=meta,
        postfix=lambda m: {"loss": f"{m['loss']:.4f}", "alpha": f"{m['alpha']:.2f}"},
        desc=f"train-ed[{cfg.name}]",
        time_limit_s=time_limit_s,
    )
    t0 = time.perf_counter()
    batches = (sharding.shard_batch(b, mesh) for b in batches_from(train, cfg, start))
    state = loop.run_loop(spec, state, start, step_fn, batches, do_eval, ckpts, log)
    wall = time.perf_counter() - t0
    if last.get("step") == int(state.step):
        final = last["metrics"]
    else:  # a finished run, re-opened: the loop ran no step
        final = validate(state, cfg, val_items, ecfg)
    ckpts.close()
    loop.plot_curves(
        workdir / "metrics.jsonl",
        workdir / "curves.png",
        {
            "train": ["loss", "emd_coarse", "cd_dense"],
            "val": ["emd_x10", "cd_paper_x1e3", "ema_emd_x10", "ema_cd_paper_x1e3"],
        },
    )
    summary = {"step": int(state.step), "wall_s": wall, "val": final}
    if summary["step"] < cfg.num_steps:
        summary["stopped"] = f"time limit ({time_limit_s:g} s) at step {summary['step']}"
    (workdir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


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
    return state.replace(ema_params=_copy(params)) if isinstance(state, EMATrainState) else state


def validate(state, cfg: C.EDConfig, val_items, ecfg: EvalConfig) -> dict:
    """Validation metrics of the raw parameters, and of the EMA's under `ema_` names."""
    m = evaluate(_predictor(state.params, cfg.model), *val_items, ecfg)
    if isinstance(state, EMATrainState):
        ema = evaluate(_predictor(state.ema_params, cfg.model), *val_items, ecfg)
        m.update({f"ema_{k}": v for k, v in ema.items()})
    return m


def selection_score(metrics: dict) -> float:
    """The validation EMD that picks the best checkpoint: the better of raw and EMA."""
    return min(metrics["emd_x10"], metrics.get("ema_emd_x10", float("inf")))


def served_params(state, metrics: dict | None):
    """The parameters a run serves: the EMA's where its validation EMD was the lower."""
    if not isinstance(state, EMATrainState) or metrics is None:
        return state.params
    # The EMA is served exactly where it is what picked the checkpoint.
    return state.ema_params if selection_score(metrics) < metrics["emd_x10"] else state.params


def _predictor(params, model_cfg: C.ModelConfig):
    return lambda points: complete_batch(params, None, points, model_cfg=model_cfg)["dense"]


def read_config(d: dict) -> C.EDConfig:
    return C.from_dict(C.EDConfig, d)


def load_ed_state(workdir: str | pathlib.Path, which: str = "best"):
    """(TrainState, EDConfig) of a trained encoder-decoder run; `which` is "best" or "latest"."""
    return loop.load_run(
        workdir,
        read_config,
        lambda c: create_train_state(c, jax.random.key(0)),
        which=which,
        what="an encoder-decoder run",
        hint="run `make train-ed` first",
    )


def load_ed(workdir: str | pathlib.Path, which: str = "best"):
    """(params, EDConfig) of a trained encoder-decoder run: with an EMA, the better of the raw
    and averaged parameters by that checkpoint's validation."""
    state, cfg = load_ed_state(workdir, which)
    return served_params(state, validation_at(workdir, int(state.step))), cfg


def validation_at(workdir: str | pathlib.Path, step: int) -> dict | None:
    """The validation row the run logged at `step` (None if there is none)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    if not path.exists():
        return None
    rows = loop.read_metrics(path, drop_torn=True)
    return next((r for r in rows if r.get("split") == "val" and r.get("step") == step), None)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Train the DPCG-Net encoder-decoder (N-DPC), eq. 1.")
    p.add_argument("--config", default="cpu", choices=sorted(C.PRESETS))
    p.add_argument("--workdir", default=None, help="default: runs/ed-<config>")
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
        "--steps",
        type=loop.positive_int,
        default=None,
        help="override the preset's number of steps (may only grow on resume)",
    )
    p.add_argument(
        "--lr-decay-steps",
        type=loop.positive_int,
        default=None,
        metavar="N",
        help="override where the cosine decay ends (or the staircase period); a new run's setting",
    )
    p.add_argument("--lr", type=float, default=None, help="override the peak learning rate")
    p.add_argument(
        "--alpha",
        type=float,
        default=None,
        help="a constant eq. 1 alpha (the dense CD's weight) instead of the preset's schedule; "
        "a new run's setting",
    )
    p.add_argument(
        "--batch-size", type=loop.positive_int, default=None, help="override the batch size"
    )
    p.add_argument(
        "--train-grid",
        type=int,
        default=None,
        metavar="K",
        help="training only: fold a random K of the g^2 grid offsets per step (the shipped "
        "model folds all); a new run's setting",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="NAME_OR_PATH",
        help="start a new run from saved parameters (shipped weights name, .npz, or a run folder), "
        "with a fresh optimiser; ignored when the workdir resumes",
    )
    p.add_argument(
        "--start-step",
        type=int,
        default=None,
        metavar="S",
        help="with --init-from: go on with the preset's plan at step S (the weights' own step), "
        "so its schedules continue instead of restarting",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        metavar="M",
        help="end the run after M minutes of training (evaluated and saved); re-running "
        "the same command goes on",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: call jax.distributed.initialize() first",
    )
    args = p.parse_args(argv)
    for flag in ("max_minutes", "lr", "alpha", "batch_size", "train_grid"):
        if (v := getattr(args, flag)) is not None and v <= 0:
            p.error(f"--{flag.replace('_', '-')} must be > 0, got {v:g}")
    return args


# Command-line flags that override one EDConfig field each: flag dest -> field.
FIELD_FLAGS = {
    "steps": "num_steps",
    "lr_decay_steps": "lr_decay_steps",
    "lr": "lr",
    "batch_size": "batch_size",
    "train_grid": "train_grid",
    "init_from": "init_from",
    "start_step": "start_step",
}


def config_from_args(args: argparse.Namespace) -> C.EDConfig:
    """The preset with the command line's overrides."""
    cfg, _ = C.preset(args.config)
    if args.data is not None:  # absolute: a GAN run started elsewhere finds the same data
        root = str(pathlib.Path(args.data).absolute())
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=root))
    if args.decoder:
        from dpcgjax.models.baselines import with_decoder

        cfg = dataclasses.replace(cfg, model=with_decoder(cfg.model, args.decoder))
    changes = {
        field: v for flag, field in FIELD_FLAGS.items() if (v := getattr(args, flag)) is not None
    }
    if args.alpha is not None:
        changes.update(alpha_boundaries=(), alpha_values=(args.alpha,))
    return dataclasses.replace(cfg, **changes)


def main(argv=None) -> None:
    args = parse_args(argv)
    sharding.initialize(args.distributed)
    cfg = config_from_args(args)
    workdir = args.workdir or f"runs/ed-{args.config}"
    limit = None if args.max_minutes is None else 60 * args.max_minutes

    def body():
        loop.lock_early(workdir)  # a busy workdir is reported before the model is built
        return train_and_evaluate(cfg, workdir, limit)

    summary = loop.cli(body, workdir, "train-ed")
    v = summary["val"]
    done = "stopped" if "stopped" in summary else "done"
    print(
        f"{done}: {workdir}  step {summary['step']}/{cfg.num_steps}  val EMD x10 "
        f"{v['emd_x10']:.4f}  CD(paper) x1e3 {v['cd_paper_x1e3']:.3f}"
    )


if __name__ == "__main__":
    main()
