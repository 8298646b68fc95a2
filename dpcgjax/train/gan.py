"""The GAN in global-feature space (DPCG-Net proper, paper III-B/C, eqs. 2-6).

The encoder and decoder of a trained ED run are frozen. x = Encoder(partial), y =
Encoder(complete); G maps x to G(x); D judges (x, y) against (x, G(x)) in d-sized chunks. One
training step is one compiled call: `d_steps` discriminator updates (a `lax.scan`), then one
generator update.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time
from collections.abc import Callable, Iterator
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from dpcgjax import config as C
from dpcgjax.completion import complete_batch, decode_coarse, encode, map_batches
from dpcgjax.data.augment import masked_view
from dpcgjax.data.partials import mask_partial
from dpcgjax.data.pcn import PackedSplit, load_packed
from dpcgjax.data.pipeline import resample
from dpcgjax.data.splits import resolve_data, validation_items
from dpcgjax.evaluation import EvalConfig, evaluate
from dpcgjax.losses.chamfer import chamfer
from dpcgjax.losses.gan import discriminator_accuracy, discriminator_loss, generator_loss
from dpcgjax.models.generator import Generator
from dpcgjax.train import feature_cache, flags, loop, sharding, trainer
from dpcgjax.train.states import (
    GANState,
    create_gan_state,
    load_ed,
    pairs_per_step,
    params_digest,
    read_ed_config,
    read_gan_config,
)


def make_gan_step(cfg: C.GANConfig, coarse_fn: Callable | None = None):
    """`gan_step(state, batch) -> (state, metrics)`; batch x, y: [d_steps, B, D].

    D is updated on each of the d_steps minibatches (eqs. 2-3), then G once on the last
    (eqs. 4-6). With `cfg.coarse_weight` > 0, G's loss adds coarse_weight times the CD-L1
    between `coarse_fn(G(x))` (the frozen decoder's coarse head, GFV [B, D] -> [B, M, 3]) and
    the batch's `truth` [1, B, P, 3], the truths of that last minibatch.
    """
    if cfg.coarse_weight > 0 and coarse_fn is None:
        raise ValueError("make_gan_step: coarse_weight > 0 needs the decoder's coarse_fn")

    def d_update(g_params, apply_g, d_state, xy):
        x, y = xy
        gx = jax.lax.stop_gradient(apply_g({"params": g_params}, x))

        def loss_fn(dp):
            real = d_state.apply_fn({"params": dp}, x, y)
            fake = d_state.apply_fn({"params": dp}, x, gx)
            return discriminator_loss(real, fake), (real, fake)

        grads, (real, fake) = jax.grad(loss_fn, has_aux=True)(d_state.params)
        acc_real, acc_fake = discriminator_accuracy(real, fake)
        metrics = {
            "loss_d": discriminator_loss(real, fake),
            "d_acc_real": acc_real,
            "d_acc_fake": acc_fake,
            "d_prob_real": jax.nn.sigmoid(real).mean(),
            "d_prob_fake": jax.nn.sigmoid(fake).mean(),
        }
        return d_state.apply_gradients(grads=grads), metrics

    @partial(jax.jit, donate_argnums=(0,))
    def gan_step(state: GANState, batch: dict):
        body = lambda d, xy: d_update(state.g.params, state.g.apply_fn, d, xy)
        d_state, d_metrics = jax.lax.scan(body, state.d, (batch["x"], batch["y"]))
        x, y = batch["x"][-1], batch["y"][-1]

        def g_loss_fn(gp):
            gx = state.g.apply_fn({"params": gp}, x)
            fake = d_state.apply_fn({"params": d_state.params}, x, gx)
            total, parts = generator_loss(
                fake,
                y,
                gx,
                feature_loss=cfg.feature_loss,
                adv_weight=cfg.adv_weight,
                feat_weight=cfg.feat_weight,
            )
            if cfg.coarse_weight > 0:
                parts["coarse"] = chamfer(coarse_fn(gx), batch["truth"][-1], "l1").mean()
                total = total + cfg.coarse_weight * parts["coarse"]
            return total, (total, parts, gx)

        g_grads, (total, parts, gx) = jax.grad(g_loss_fn, has_aux=True)(state.g.params)
        metrics = {k: v[-1] for k, v in d_metrics.items()}
        metrics.update(
            loss_g=total, g_adv=parts["adv"], g_feat=parts["feat"], l1_gx_y=jnp.abs(gx - y).mean()
        )
        if "coarse" in parts:
            metrics["g_coarse"] = parts["coarse"]
        new = state.replace(
            g=state.g.apply_gradients(grads=g_grads), d=d_state, step=state.step + 1
        )
        return new, metrics

    return gan_step


# ---------------------------------------------------------------------------------------------
# Features of the frozen encoder.


def _encode_all(ed_params, model_cfg, clouds: np.ndarray, batch_size: int, desc: str) -> np.ndarray:
    """clouds [K, N, 3] -> GFVs [K, D], batch_size clouds per call of one compiled encoder."""
    enc = jax.jit(lambda p, pts: encode(p, model_cfg, pts))
    return map_batches(
        lambda pts: enc(ed_params, pts), clouds, batch_size, progress=True, desc=desc
    )


def pair_views(packed: PackedSplit, max_pairs: int | None, seed: int) -> np.ndarray:
    """The partial views the GAN trains on: all of them, or a seeded subset of max_pairs."""
    views = np.arange(len(packed))
    if max_pairs is None or max_pairs >= len(views):
        return views
    return np.sort(np.random.default_rng([seed, 7]).choice(views, max_pairs, replace=False))


def features(
    ed_params,
    model_cfg: C.ModelConfig,
    packed: PackedSplit,
    n_input: int,
    seed: int,
    batch_size: int = 16,
    views=None,
    mask_frac: float = 0.0,
    mask_ratio: tuple[float, float] = C.MASK_RATIO,
    cache: pathlib.Path | None = None,
    params_sha256: str | None = None,
):
    """x [V, D] for the partial views `views` (default all; resampled once, from `seed`) and
    y [M, D] for every complete cloud (a fixed random n_input-subset: the encoder was trained on
    n_input points). With `mask_frac`, `masked_partials` replaces that share of the views.
    With `cache` (a run folder), features computed before from the same encoder and the same
    input clouds are read back instead (`feature_cache`); `params_sha256` is
    `params_digest(ed_params)` when the caller has it already."""
    rng = np.random.default_rng(seed)
    views = np.arange(len(packed)) if views is None else views
    partials = np.stack([resample(packed.partial(v), n_input, rng) for v in views]).astype(
        np.float32
    )
    if mask_frac > 0:
        partials = masked_partials(packed, views, partials, mask_frac, mask_ratio, seed)
    completes = np.stack(
        [c[rng.choice(len(c), n_input, replace=False)] for c in packed.complete]
    ).astype(np.float32)

    def compute() -> dict[str, np.ndarray]:
        return {
            "x": _encode_all(ed_params, model_cfg, partials, batch_size, "encode partials"),
            "y": _encode_all(ed_params, model_cfg, completes, batch_size, "encode completes"),
        }

    if cache is None:  # no digest of 50 MB of inputs for a run that keeps nothing
        arrays = compute()
    else:
        key = feature_cache.inputs_key(
            params_sha256 or params_digest(ed_params),
            C.to_dict(model_cfg),
            {"partials": partials, "completes": completes},
        )
        arrays, _ = feature_cache.cached(cache, key, compute)
    return arrays["x"], arrays["y"]


def masked_partials(
    packed: PackedSplit,
    views: np.ndarray,
    partials: np.ndarray,
    frac: float,
    ratio: tuple[float, float],
    seed: int,
) -> np.ndarray:
    """partials [V, N, 3] with a seeded `frac` of them replaced by their view's truth without
    r ~ U(ratio) of its points nearest a random one (`augment.masked_view`). Its own rng, so
    the depth views' resampling is the same with and without it."""
    rng = np.random.default_rng([seed, 13])
    out = partials.copy()
    for i in np.flatnonzero(rng.random(len(views)) < frac):
        complete = packed.complete[packed.partial_model[views[i]]]
        out[i] = masked_view(complete, partials.shape[1], ratio, rng)
    return out


def truth_subsets(packed: PackedSplit, n: int, seed: int) -> np.ndarray:
    """[M, n, 3] float32: a fixed seeded n-point subset of every complete cloud (`resample`),
    the truths that `coarse_weight`'s term compares with."""
    rng = np.random.default_rng([seed, 17])
    return np.stack([resample(c, n, rng) for c in packed.complete]).astype(np.float32)


def gan_batches(
    x: np.ndarray,
    y_of_pair: np.ndarray,
    cfg: C.GANConfig,
    start_step: int,
    truths: tuple[np.ndarray, np.ndarray] | None = None,
) -> Iterator[dict]:
    """Deterministic by (seed, step): epoch e uses permutation rng(seed, e).

    `truths` = (clouds [M, P, 3], cloud of each pair [V]): each batch also holds `truth`
    [1, B, P, 3], the truths of its last minibatch (the one G steps on; the leading axis keeps
    the batch on axis 1, where the data mesh splits x and y)."""
    n = len(x)
    per = pairs_per_step(cfg)
    spe = loop.steps_per_epoch(n, per)
    epoch, skip = divmod(start_step, spe)
    while True:
        perm = np.random.default_rng([cfg.seed, epoch]).permutation(n)
        for i in range(skip, spe):
            idx = perm[i * per : (i + 1) * per]
            if len(idx) < per:  # fewer pairs than one step needs: wrap around
                idx = np.resize(perm, per)
            idx = idx.reshape(cfg.d_steps, cfg.batch_size)
            batch = {"x": x[idx], "y": y_of_pair[idx]}
            if truths is not None:
                clouds, cloud_of_pair = truths
                batch["truth"] = clouds[cloud_of_pair[idx[-1:]]]
            yield batch
        epoch, skip = epoch + 1, 0


# ---------------------------------------------------------------------------------------------
# Evaluation: ED alone against ED + G, on depth partials and masked partials.


def mask_rng(seed: int, ratio: float) -> np.random.Generator:
    """The masking rng of (seed, ratio); int(ratio * 100) would give 0.29 the key 28."""
    return np.random.default_rng([seed, int(round(ratio * 100))])


def masked_items(completes: np.ndarray, labels: np.ndarray, ratio: float, seed: int):
    rng = mask_rng(seed, ratio)
    partials = [mask_partial(c, ratio, rng) for c in completes]
    return partials, completes, labels


def compare(
    ed_params,
    g_params,
    ed_cfg: C.EDConfig,
    gan_cfg: C.GANConfig,
    items,
    ecfg: EvalConfig,
    desc="",
    dpcg_metrics: dict | None = None,
) -> dict:
    """EMD x10 / CD of N-DPC (ED alone) and DPCG-Net (ED + G) on the same items.

    `dpcg_metrics`: DPCG-Net's `evaluate` on these items, where the caller already has it.
    """
    ned = lambda pts: complete_batch(ed_params, None, pts, model_cfg=ed_cfg.model)["dense"]
    dpcg = lambda pts: complete_batch(
        ed_params, g_params, pts, model_cfg=ed_cfg.model, gan_cfg=gan_cfg
    )["dense"]
    a = evaluate(ned, *items, ecfg, desc=f"{desc} ned")
    b = dpcg_metrics
    if b is None:
        b = evaluate(dpcg, *items, ecfg, desc=f"{desc} dpcg")
    return {"ned": a, "dpcg": b, "rel_change_emd": (b["emd_x10"] - a["emd_x10"]) / a["emd_x10"]}


# ---------------------------------------------------------------------------------------------


class GANTask:
    """G and D as a `trainer.Task`, on the frozen encoder of `ed_workdir`: the global features
    of every training pair are computed once, then each step is `make_gan_step`."""

    kind = "gan"
    extends = ("epochs",)
    curves = {
        "train": ["loss_d", "loss_g", "g_adv", "g_feat", "l1_gx_y"],
        "val": ["l1_gx_y", "l1_x_y", "emd_x10"],
    }
    reload_at = None
    read_config = staticmethod(read_gan_config)

    def __init__(self, ed_workdir: str | pathlib.Path, data: str | None = None):
        self.ed_workdir, self.data = ed_workdir, data

    def sidecars(self, cfg: C.GANConfig, workdir: pathlib.Path) -> dict:
        self.ed_params, self.ed_cfg = load_ed(self.ed_workdir)
        self.workdir = workdir
        self.ed_sha256 = params_digest(self.ed_params)
        data = self.data
        self.root = (
            pathlib.Path(data).absolute() if data else _ed_data_root(self.ed_workdir, self.ed_cfg)
        )
        ed_json = {
            "ed_workdir": _same_path(workdir, "ed_workdir", self.ed_workdir),
            "data_root": _same_path(workdir, "data_root", self.root),
            "ed_params_sha256": self.ed_sha256,
        }
        return {"ed.json": ed_json}

    def initial_state(self, cfg: C.GANConfig) -> GANState:
        return create_gan_state(cfg, self.ed_cfg.model.gfv_dim, jax.random.key(cfg.seed))

    def setup(self, cfg: C.GANConfig, state: GANState, start: int) -> trainer.Plan:
        self.cfg = cfg
        ed_params, ed_cfg = self.ed_params, self.ed_cfg
        n_input = ed_cfg.data.n_input
        train = load_packed(self.root, "train")
        val = load_packed(self.root, "val")
        t0 = time.perf_counter()
        views = pair_views(train, cfg.max_pairs, cfg.seed)
        self.x, y = features(
            ed_params,
            ed_cfg.model,
            train,
            n_input,
            cfg.seed,
            views=views,
            mask_frac=cfg.mask_frac,
            mask_ratio=cfg.mask_ratio,
            cache=self.workdir,
            params_sha256=self.ed_sha256,
        )
        self.feature_cache_s = time.perf_counter() - t0
        model_of_pair = train.partial_model[views]
        self.y_of_pair = y[model_of_pair]
        self.truths = None
        if cfg.coarse_weight > 0:
            self.truths = (truth_subsets(train, cfg.truth_points, cfg.seed), model_of_pair)
        self.val_items = validation_items(val, cfg.n_val, cfg.seed)
        self.vx = _encode_all(
            ed_params,
            ed_cfg.model,
            np.stack(
                [resample(p, n_input, np.random.default_rng(cfg.seed)) for p in self.val_items[0]]
            ).astype(np.float32),
            16,
            "encode val",
        )
        self.vy = _encode_all(
            ed_params,
            ed_cfg.model,
            np.stack(
                [
                    c[np.random.default_rng(cfg.seed).choice(len(c), n_input, replace=False)]
                    for c in self.val_items[1]
                ]
            ).astype(np.float32),
            16,
            "encode val gt",
        )
        self.ecfg = EvalConfig(
            n_input=n_input,
            eval_points=ed_cfg.eval_points,
            batch_size=ed_cfg.batch_size,
            seed=cfg.seed,
        )
        self.gen = Generator(cfg, ed_cfg.model.gfv_dim)
        self.l1_x = float(np.abs(self.vx - self.vy).mean())
        self.last = {}  # the loop's evaluation of the final step is DPCG-Net's depth comparison
        num_steps = cfg.epochs * loop.steps_per_epoch(len(self.x), pairs_per_step(cfg))
        meta = {"kind": "gan", "config": C.to_dict(cfg), "ed_workdir": str(self.ed_workdir)}
        return trainer.Plan(
            state,
            start,
            num_steps,
            meta,
            batch_rows=cfg.batch_size,
            batch_axis=1,
            samples_per_step=pairs_per_step(cfg),
        )

    def make_step(self):
        ed_params, model_cfg = self.ed_params, self.ed_cfg.model
        return make_gan_step(self.cfg, lambda gfv: decode_coarse(ed_params, model_cfg, gfv))

    def batches(self, start: int) -> Iterator[dict]:
        return gan_batches(self.x, self.y_of_pair, self.cfg, start, self.truths)

    def evaluate(self, s: GANState, step: int) -> tuple[dict, float]:
        gx = np.asarray(self.gen.apply({"params": s.g.params}, self.vx))
        dense = lambda pts: complete_batch(
            self.ed_params, s.g.params, pts, model_cfg=self.ed_cfg.model, gan_cfg=self.cfg
        )["dense"]
        m = evaluate(dense, *self.val_items, self.ecfg)
        self.last = {"step": step, "metrics": m}
        return {
            "l1_gx_y": float(np.abs(gx - self.vy).mean()),
            "l1_x_y": self.l1_x,
            "emd_x10": m["emd_x10"],
            "cd_paper_x1e3": m["cd_paper_x1e3"],
        }, m["emd_x10"]

    def postfix(self, m: dict) -> dict:
        return {
            "D": f"{m['loss_d']:.3f}",
            "G": f"{m['loss_g']:.3f}",
            "acc r/f": f"{m['d_acc_real']:.2f}/{m['d_acc_fake']:.2f}",
            "L1": f"{m['l1_gx_y']:.4f}",
        }

    def summary(self, state: GANState, wall_s: float) -> dict:
        cfg, ed_params, ed_cfg, items = self.cfg, self.ed_params, self.ed_cfg, self.val_items
        g_params = state.g.params
        dpcg_depth = self.last["metrics"] if self.last.get("step") == int(state.step) else None
        return {
            "step": int(state.step),
            "wall_s": wall_s,
            "feature_cache_s": self.feature_cache_s,
            "depth": compare(
                ed_params, g_params, ed_cfg, cfg, items, self.ecfg, "depth", dpcg_metrics=dpcg_depth
            ),
            "mask80": compare(
                ed_params,
                g_params,
                ed_cfg,
                cfg,
                masked_items(items[1], items[2], 0.8, cfg.seed),
                self.ecfg,
                "mask80",
            ),
        }


def train_and_evaluate(
    cfg: C.GANConfig,
    workdir: str | pathlib.Path,
    ed_workdir: str | pathlib.Path,
    data: str | None = None,
    time_limit_s: float | None = None,
) -> dict:
    """Trains (or resumes) G and D on the frozen encoder of `ed_workdir`; returns the summary.
    With `time_limit_s`, the run stops (evaluated and saved) once that many seconds of training
    are spent; calling again goes on."""
    task = GANTask(ed_workdir, data)
    return trainer.run(task, cfg, workdir, time_limit_s=time_limit_s).summary


def _same_path(workdir: pathlib.Path, key: str, path) -> str:
    """`path` made absolute and normalised (`../g6/E` and `E` are one folder); where the run's
    `ed.json` names the same folder under `key` in another spelling (an older run's relative
    one), that spelling is kept, so the resume is not refused."""
    new = os.path.abspath(path)
    try:
        held = json.loads((workdir / "ed.json").read_text())[key]
    except (OSError, ValueError, KeyError, TypeError):
        return new
    return held if isinstance(held, str) and os.path.abspath(held) == new else new


def _ed_data_root(ed_workdir, ed_cfg: C.EDConfig) -> pathlib.Path:
    """The data the ED run of `ed_workdir` trained on, as its checkpoint records it; where that
    is gone (or an imported run records none), its config's data. A relative record (older
    runs) that is not found from here is refused: building the data anew would put it in the
    working directory, outside every folder named."""
    saved = loop.read_meta(ed_workdir).get("data_root")
    if saved and pathlib.Path(saved).exists():
        return pathlib.Path(saved).absolute()
    if saved and not pathlib.Path(saved).is_absolute():
        raise FileNotFoundError(
            f"{ed_workdir} records its data as {saved!r}, relative to the folder it was trained "
            "in and not found from here; run from that folder or pass --data"
        )
    return resolve_data(ed_cfg)


def ensure_ed_run(ed_workdir: pathlib.Path, ed_cfg: C.EDConfig, data: str | None) -> None:
    """Trains the GAN's missing encoder-decoder first (the preset's, on `data`), or finishes an
    interrupted one (with its own saved config); an interrupt says the ED's folder holds it."""
    from dpcgjax.train import ed as ed_mod

    if trainer.finished(ed_workdir):
        return
    if loop.has_checkpoint(ed_workdir):
        print(f"[train-gan] the encoder-decoder run in {ed_workdir} is unfinished: finishing it")
        ed_cfg = read_ed_config(loop.read_json(ed_workdir / "config.json"))
    else:
        print(f"[train-gan] no encoder-decoder checkpoint in {ed_workdir}: training it first")
        if data is not None:
            ed_cfg = dataclasses.replace(ed_cfg, data=dataclasses.replace(ed_cfg.data, root=data))
    try:
        ed_mod.train_and_evaluate(ed_cfg, ed_workdir)
    except loop.Interrupted as e:
        print(
            f"\ntrain-gan: interrupted while training its encoder-decoder: the checkpoint of "
            f"step {e.step} is saved in {ed_workdir}; re-run the same command to resume",
            file=sys.stderr,
        )
        raise SystemExit(128 + int(e.signum)) from None


# Command-line flags that override one GANConfig field each.
OVERRIDES = (
    flags.Override("--feature-loss", "feature_loss", choices=C.FEATURE_LOSSES),
    flags.Override("--chunk", "chunk", flags.count(1), "discriminator chunk size d"),
    flags.Override(
        "--epochs",
        "epochs",
        flags.count(1),
        "override the preset's epochs (may only grow on resume)",
    ),
    flags.Override(
        "--mask-frac",
        "mask_frac",
        float,
        "train G on this share of pairs with the truth masked (30-85 %% removed nearest a "
        "random point) in place of the depth view; a new run's setting",
        metavar="F",
    ),
    flags.Override(
        "--coarse-weight",
        "coarse_weight",
        float,
        "add this weight times CD-L1(coarse(G(x)), truth), through the frozen decoder's coarse "
        "head, to G's loss (0: eq. 6 alone)",
        metavar="W",
    ),
    flags.Override(
        "--residual",
        "residual",
        flags.boolean,
        "G(x) = x + F(x), starting as the identity (N-DPC): yes or no",
        metavar="YES|NO",
    ),
)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(
        prog="train-gan",
        description="Train DPCG-Net's GAN in GFV space on a frozen encoder-decoder.",
    )
    p.add_argument("--config", default="cpu", choices=sorted(C.PRESETS))
    p.add_argument(
        "--ed-workdir",
        default=None,
        help="the encoder-decoder run to freeze (default runs/ed-<config>)",
    )
    flags.add_run_flags(p, "runs/gan-<config>")
    p.add_argument(
        "--data", default=None, help="dataset root in PCN layout (default: the ED run's data)"
    )
    flags.add_overrides(p, OVERRIDES)
    args = p.parse_args(argv)
    ed_cfg, cfg = C.preset(args.config)
    cfg = flags.apply_overrides(cfg, args, OVERRIDES, p)
    sharding.initialize(args.distributed)
    ed_workdir = pathlib.Path(args.ed_workdir or f"runs/ed-{args.config}")
    workdir = args.workdir or f"runs/gan-{args.config}"
    data = None if args.data is None else str(pathlib.Path(args.data).absolute())

    def body():
        ensure_ed_run(ed_workdir, ed_cfg, data)
        return train_and_evaluate(cfg, workdir, ed_workdir, data, flags.time_limit_s(args))

    s = trainer.command("train-gan", workdir, body)
    if "stopped" in s:
        print(f"stopped: {workdir}  step {s['step']} ({s['stopped']}); re-run to go on")
    for name in ("depth", "mask80"):
        r = s[name]
        print(
            f"{name}: EMD x10 N-DPC {r['ned']['emd_x10']:.4f}  DPCG-Net "
            f"{r['dpcg']['emd_x10']:.4f}  change {100 * r['rel_change_emd']:+.1f}%"
        )


if __name__ == "__main__":
    main()
