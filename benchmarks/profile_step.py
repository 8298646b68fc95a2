"""Profile: where the time of a preset's encoder-decoder train step goes, by ablation.

The real step (`dpcgjax.train.ed.make_train_step`) on the real training batches of the `cpu`
preset (batch 8, from the shipped `cpu` weights, so the outputs are a trained model's), and
beside it the same step with one piece taken out or replaced, plus the loss pieces alone:

* `step`: the step as trained;
* `step, no EMD`: the coarse EMD term dropped from the loss;
* `step, no chamfer`: the dense chamfer term dropped;
* `step, model only`: both dropped (a vdot of the outputs with fixed cotangents, so the
  backward pass runs through the whole network);
* `forward`: the network's forward alone;
* `emd (fwd+bwd)`, `chamfer (fwd+bwd)`: the two losses alone on the step's outputs;
* `chamfer kNN`: the chamfer's nearest-neighbour search alone (no gradient);
* `local kNN`: the decoder's coarse self-kNN (`knn_indices`) alone.

All cases alternate round by round in one process, so a shared machine's drift falls on all
of them alike (their ratios hold under load).

    python -m benchmarks.profile_step [--preset cpu-fast] [--rounds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import statistics
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks.bench_train import interleaved, load_average
from dpcgjax import api
from dpcgjax import config as C
from dpcgjax.data.pcn import load_packed
from dpcgjax.losses.chamfer import chamfer, nearest_indices
from dpcgjax.losses.emd import emd
from dpcgjax.models.decoder import knn_indices
from dpcgjax.train import ed


def _step_without(cfg: C.EDConfig, drop: frozenset[str]):
    """The train step of `cfg` with the loss terms in `drop` ("emd", "chamfer") removed; with
    both removed, the outputs meet fixed random cotangents instead."""
    alpha_fn = ed.alpha_schedule(cfg)
    base_key = jax.random.key(cfg.seed)

    def loss_fn(params, apply_fn, batch, alpha, key, grid_idx):
        out = apply_fn({"params": params}, batch["partial"], grid_idx=grid_idx)
        gt = batch["complete"]
        loss = 0.0
        if "emd" not in drop:
            idx = jax.random.choice(key, gt.shape[1], (cfg.model.n_coarse,), replace=False)
            loss += emd(out["coarse"], gt[:, idx], mode="train").mean()
        if "chamfer" not in drop:
            loss += alpha * chamfer(out["dense"], gt, variant="paper").mean()
        if {"emd", "chamfer"} <= drop:
            ct = jax.random.normal(jax.random.key(1), out["dense"].shape)
            loss = jnp.vdot(out["dense"], ct) + jnp.sum(out["coarse"])
        return loss

    @partial(jax.jit, donate_argnums=(0,))
    def step(state, batch):
        key = jax.random.fold_in(base_key, state.step)
        grads = jax.grad(loss_fn)(
            state.params,
            state.apply_fn,
            batch,
            alpha_fn(state.step),
            key,
            ed.train_grid_idx(cfg, key),
        )
        new = state.apply_gradients(grads=grads)
        if cfg.ema_decay is not None:
            new = new.replace(ema_params=ed.ema_update(state.ema_params, new.params, cfg.ema_decay))
        return new, optax.tree.norm(grads)

    return step


class Stepper:
    """A train step on a fixed batch, compiled and warm; each call runs one step."""

    def __init__(self, step, state, batch):
        self.step, self.state, self.batch = step, state, batch
        self()

    def __call__(self):
        self.state, out = self.step(self.state, self.batch)
        jax.block_until_ready(out)


def profile(preset: str, rounds: int, pause: int | None = None) -> dict:
    cfg = dataclasses.replace(C.preset(preset)[0], batch_size=8, data=C.preset("cpu")[0].data)
    packed = load_packed(ed.resolve_data(C.preset("cpu")[0]), "train")
    batch = jax.device_put(next(ed.batches_from(packed, cfg, 100)))
    params = jax.tree.map(jnp.asarray, api.load_weights(api.resolve_checkpoint("cpu"))[0])

    def state():
        # Own buffers: each step donates its state.
        fresh = jax.tree.map(jnp.copy, params)
        return ed.with_params(ed.create_train_state(cfg, jax.random.key(0)), fresh)

    apply = state().apply_fn
    key = jax.random.key(5)
    grid_idx = ed.train_grid_idx(cfg, key)
    fwd = jax.jit(lambda p, x: apply({"params": p}, x, grid_idx=grid_idx))
    out = fwd(params, batch["partial"])
    gt = batch["complete"]
    sub = gt[:, np.random.default_rng(0).choice(gt.shape[1], cfg.model.n_coarse, replace=False)]
    emd_grad = jax.jit(jax.value_and_grad(lambda c, g: emd(c, g, mode="train").mean()))
    cd_grad = jax.jit(jax.value_and_grad(lambda d, g: chamfer(d, g, variant="paper").mean()))
    knn = jax.jit(lambda d, g: nearest_indices(d, g))
    local = jax.jit(lambda c: knn_indices(c, cfg.model.local_k))

    def bound(fn, *args):
        fn(*args)  # compile, warm up
        return lambda: jax.block_until_ready(fn(*args))

    cases = {
        "step": Stepper(ed.make_train_step(cfg), state(), batch),
        "step, no EMD": Stepper(_step_without(cfg, frozenset({"emd"})), state(), batch),
        "step, no chamfer": Stepper(_step_without(cfg, frozenset({"chamfer"})), state(), batch),
        "step, model only": Stepper(
            _step_without(cfg, frozenset({"emd", "chamfer"})), state(), batch
        ),
        "forward": bound(fwd, params, batch["partial"]),
        "emd (fwd+bwd)": bound(emd_grad, out["coarse"], sub),
        "chamfer (fwd+bwd)": bound(cd_grad, out["dense"], gt),
        "chamfer kNN": bound(knn, out["dense"], gt),
        "local kNN": bound(local, out["coarse"]),
    }
    load = load_average()
    if pause is not None:  # stops another process for the timed rounds only
        os.kill(pause, signal.SIGSTOP)
    try:
        times = interleaved({k: (v, 1) for k, v in cases.items()}, rounds, desc="profile_step")
    finally:
        if pause is not None:
            os.kill(pause, signal.SIGCONT)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "preset": preset,
        "batch_size": 8,
        "n_dense": int(out["dense"].shape[1]),
        "rounds": rounds,
        "load_avg": [load, load_average()],
        "median_s": med,
        "share_of_step": {k: v / med["step"] for k, v in med.items()},
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu-fast", choices=sorted(C.PRESETS))
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", default=None, help="also write the result here")
    p.add_argument(
        "--pause",
        type=int,
        default=None,
        metavar="PID",
        help="stop this process (SIGSTOP) during the timed rounds, and resume it after",
    )
    args = p.parse_args(argv)
    res = profile(args.preset, args.rounds, args.pause)
    for k, v in res["median_s"].items():
        print(f"{k:22s} {v * 1e3:8.1f} ms  {res['share_of_step'][k]:6.1%}")
    print("load average:", res["load_avg"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
