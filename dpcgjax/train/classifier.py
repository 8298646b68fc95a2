"""Training and applying the PointNet classifier of the classification test (paper IV-E, Table VII).

The paper trains the classifier on the ground truths of ShapeNet (PCN's training split) and
then classifies partial clouds and completions. Here: complete clouds of the train split,
a fresh random subset of ``n_points`` per model per step, light augmentation (PCN data is
canonically aligned, so no rotations: an isotropic scale and clipped Gaussian jitter), Adam
with PointNet's staircase decay, a jitted step and the shared trainer of `train.trainer`.

`train_classifier(cfg, root, workdir)` is the notebook entry point; `python -m
dpcgjax.train.classifier` only parses flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import pathlib
import tempfile
from collections.abc import Iterator, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state

from dpcgjax import config as C
from dpcgjax.completion import map_batches
from dpcgjax.config import ClassifierConfig
from dpcgjax.data.pcn import CATEGORIES, PackedSplit, load_packed
from dpcgjax.data.pipeline import epoch_order, resample
from dpcgjax.models.classifier import PointNetClassifier
from dpcgjax.train import flags, loop, sharding, trainer

PRESETS = C.CLASSIFIER_PRESETS
preset = C.classifier_preset


# ---------------------------------------------------------------------------------------------
# Model, state, step


def make_model(cfg: ClassifierConfig) -> PointNetClassifier:
    return PointNetClassifier(
        n_classes=cfg.n_classes,
        point_mlp=cfg.point_mlp,
        head_mlp=cfg.head_mlp,
        dropout_rate=cfg.dropout_rate,
    )


def model_from_params(params) -> PointNetClassifier:
    """The `PointNetClassifier` whose parameters these are (layer widths read off the kernels),
    so trained params alone are enough to classify."""
    try:
        point = params["points"]
        point_mlp = tuple(point[f"dense_{i}"]["kernel"].shape[1] for i in range(len(point)))
        heads = sorted(k for k in params if k.startswith("head_"))
        head_mlp = tuple(params[f"head_{i}"]["kernel"].shape[1] for i in range(len(heads)))
        n_classes = params["logits"]["kernel"].shape[1]
    except (KeyError, TypeError, AttributeError, IndexError):
        raise ValueError(
            "params are not PointNetClassifier parameters (expected 'points/dense_i', "
            "'head_i' and 'logits' kernels, as train_classifier returns them)"
        ) from None
    return PointNetClassifier(n_classes=n_classes, point_mlp=point_mlp, head_mlp=head_mlp)


def create_train_state(cfg: ClassifierConfig, rng: jax.Array) -> train_state.TrainState:
    model = make_model(cfg)
    params = jax.jit(model.init)(rng, jnp.zeros((1, cfg.n_points, 3), jnp.float32))["params"]
    lr = loop.lr_schedule(cfg.lr, cfg.lr_decay_steps, cfg.lr_decay_rate)
    return train_state.TrainState.create(apply_fn=model.apply, params=params, tx=optax.adam(lr))


def augment(key: jax.Array, points: jnp.ndarray, cfg: ClassifierConfig) -> jnp.ndarray:
    """points [B, N, 3] -> [B, N, 3]: one isotropic scale per cloud, clipped jitter per point.

    No rotation: PCN clouds are canonically aligned (up = +y, nose = +x), and so are the
    partials and completions the classifier is tested on.
    """
    k_scale, k_jit = jax.random.split(key)
    lo, hi = cfg.scale_range
    scale = jax.random.uniform(k_scale, (points.shape[0], 1, 1), minval=lo, maxval=hi)
    noise = jnp.clip(
        cfg.jitter * jax.random.normal(k_jit, points.shape), -cfg.jitter_clip, cfg.jitter_clip
    )
    return points * scale + noise


def make_train_step(cfg: ClassifierConfig):
    """A pure, jitted `train_step(state, batch) -> (state, metrics)` that donates the state.

    ``batch``: ``{"points": [B, n_points, 3] f32, "label": [B] i32}``. The step's keys are
    the seed folded with the step, so a resumed run draws what an uninterrupted one draws.
    """
    base_key = jax.random.key(cfg.seed)

    @functools.partial(jax.jit, donate_argnums=(0,))
    def train_step(state: train_state.TrainState, batch: dict):
        k_aug, k_drop = jax.random.split(jax.random.fold_in(base_key, state.step))
        points = augment(k_aug, batch["points"], cfg)

        def loss_fn(params):
            logits = state.apply_fn(
                {"params": params}, points, train=True, rngs={"dropout": k_drop}
            )
            return optax.softmax_cross_entropy_with_integer_labels(
                logits, batch["label"]
            ).mean(), logits

        (loss, logits), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        metrics = {
            "loss": loss,
            "accuracy": jnp.mean(logits.argmax(-1) == batch["label"]),
            "grad_norm": optax.tree.norm(grads),
        }
        return state.apply_gradients(grads=grads), metrics

    return train_step


# ---------------------------------------------------------------------------------------------
# Data


def training_models(packed: PackedSplit) -> np.ndarray:
    """``[M'] int64``: the models of a split whose synset is one of PCN's 8 (label >= 0)."""
    models = np.flatnonzero(packed.labels >= 0)
    if len(models) == 0:
        raise ValueError(
            "the split has no model of PCN's 8 categories (all labels are -1); "
            f"expected synsets of {CATEGORIES}"
        )
    return models


def batch_at(
    packed: PackedSplit, models: np.ndarray, cfg: ClassifierConfig, step: int
) -> dict[str, np.ndarray]:
    """The batch of training step ``step``, a pure function of (seed, step).

    Models go in epochs (a permutation per epoch; fewer models than a batch repeat within
    it); each complete cloud gives a fresh random ``n_points`` subset.

    Returns:
      ``{"points": [B, n_points, 3] f32, "label": [B] i32}``.
    """
    b = cfg.batch_size
    per_epoch = loop.steps_per_epoch(len(models), b)
    epoch, i = divmod(step, per_epoch)
    order = np.resize(models[epoch_order(len(models), cfg.seed, epoch)], per_epoch * b)
    chosen = order[i * b : (i + 1) * b]
    rng = np.random.default_rng([cfg.seed, step, 1])
    points = np.stack([resample(packed.complete[m], cfg.n_points, rng) for m in chosen]).astype(
        np.float32
    )
    return {"points": points, "label": packed.labels[chosen].astype(np.int32)}


def _batches(
    packed: PackedSplit, models: np.ndarray, cfg: ClassifierConfig, start: int
) -> Iterator[dict]:
    step = start
    while True:
        yield batch_at(packed, models, cfg, step)
        step += 1


# ---------------------------------------------------------------------------------------------
# Inference


@functools.lru_cache(maxsize=16)
def _logits_fn(model: PointNetClassifier):
    return jax.jit(lambda params, points: model.apply({"params": params}, points))


def _clouds(clouds) -> list[np.ndarray]:
    if not isinstance(clouds, (list, tuple)):
        arr = np.asarray(clouds)
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(
                "clouds must be [K, N, 3] or a list of [N_i, 3] arrays, got shape "
                f"{list(arr.shape)}"
            )
        clouds = list(arr)
    out = []
    for i, c in enumerate(clouds):
        c = np.asarray(c)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0 or not np.isfinite(c).all():
            raise ValueError(
                f"cloud {i} must be a non-empty finite [N, 3] array, got shape {list(c.shape)}"
            )
        out.append(c)
    if not out:
        raise ValueError("no clouds to classify; expected at least one [N, 3] array")
    return out


def predict_logits(
    params,
    clouds: Sequence[np.ndarray] | np.ndarray,
    n_points: int = 2048,
    batch_size: int = 32,
    seed: int = 0,
) -> np.ndarray:
    """Class logits ``[K, n_classes]`` of K clouds of any sizes.

    Each cloud is resampled to ``n_points`` (`dpcgjax.data.pipeline.resample`, seeded by
    ``seed``), then batches of a fixed size go through one compiled forward pass
    (`dpcgjax.completion.map_batches`).
    """
    clouds = _clouds(clouds)
    if int(n_points) != n_points or n_points < 1 or int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(
            f"n_points and batch_size must be positive integers, got {n_points} and {batch_size}"
        )
    model = model_from_params(params)
    fn = _logits_fn(model)
    rng = np.random.default_rng(seed)
    points = np.stack([resample(c, n_points, rng) for c in clouds]).astype(np.float32)
    logits = map_batches(lambda pts: fn(params, pts), points, min(batch_size, len(points)))
    chex.assert_shape(logits, (len(clouds), model.n_classes))
    return logits


def predict_labels(
    params,
    clouds: Sequence[np.ndarray] | np.ndarray,
    n_points: int = 2048,
    batch_size: int = 32,
    seed: int = 0,
) -> np.ndarray:
    """Predicted labels ``[K] int64`` (indices into `CATEGORIES`); see `predict_logits`."""
    return predict_logits(params, clouds, n_points, batch_size, seed).argmax(-1)


def accuracy(
    params,
    clouds: Sequence[np.ndarray] | np.ndarray,
    labels: np.ndarray,
    n_points: int = 2048,
    batch_size: int = 32,
    seed: int = 0,
) -> float:
    """The fraction of clouds whose predicted label equals ``labels [K]`` (Table VII)."""
    labels = np.asarray(labels)
    n = len(clouds)
    if labels.shape != (n,):
        raise ValueError(
            f"accuracy needs one label per cloud: {n} clouds, labels of shape {list(labels.shape)}"
        )
    return float(np.mean(predict_labels(params, clouds, n_points, batch_size, seed) == labels))


def confusion_matrix(
    labels: np.ndarray, predicted: np.ndarray, n_classes: int = len(CATEGORIES)
) -> np.ndarray:
    """``[C, C] int64``: row = true class, column = predicted class (paper Fig. 8)."""
    labels, predicted = np.asarray(labels), np.asarray(predicted)
    if labels.shape != predicted.shape or labels.ndim != 1:
        raise ValueError(
            f"labels and predicted must be [K] each, got {list(labels.shape)} and "
            f"{list(predicted.shape)}"
        )
    if len(labels) and (
        min(labels.min(), predicted.min()) < 0 or max(labels.max(), predicted.max()) >= n_classes
    ):
        raise ValueError(f"labels must lie in [0, {n_classes})")
    out = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(out, (labels, predicted), 1)
    return out


# ---------------------------------------------------------------------------------------------
# Training


def train_classifier(
    cfg: ClassifierConfig,
    root: str | pathlib.Path,
    workdir: str | pathlib.Path | None = None,
    time_limit_s: float | None = None,
):
    """Trains the classifier on the complete clouds of ``root``'s train split.

    Args:
      cfg: the run.
      root: a dataset in PCN layout (`dpcgjax.data.pcn`), e.g. the synthetic build.
      workdir: checkpoints, ``metrics.jsonl``, ``config.json`` and ``summary.json`` go here.
        A finished run there is reloaded instead of retrained; an unfinished one resumes.
        None: train in a temporary folder that is removed afterwards.
      time_limit_s: stop (evaluated and saved) once that many seconds of steps are spent; the
        metrics then say ``stopped``, and calling again goes on.

    Returns:
      ``(params, metrics)``; metrics: ``step``, ``train_loss``, ``train_accuracy`` (the last
      logged training batch), ``eval_accuracy`` (complete clouds of ``cfg.eval_split``, or
      None if that split is absent), ``wall_s``, ``reloaded``.

    Raises:
      FileNotFoundError: no dataset at ``root``.
      ValueError: ``workdir`` holds a run of another config.
    """
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="dpcgjax-classifier-") as tmp:
            return train_classifier(cfg, root, tmp, time_limit_s)
    task = ClassifierTask(pathlib.Path(root), pathlib.Path(workdir))
    out = trainer.run(task, cfg, workdir, time_limit_s=time_limit_s)
    return out.state.params, dict(out.summary, reloaded=out.reloaded)


def _eval_items(root: pathlib.Path, cfg: ClassifierConfig):
    try:
        packed = load_packed(root, cfg.eval_split)
    except FileNotFoundError:
        return None
    models = training_models(packed)[: cfg.n_eval]
    return packed.complete[models], packed.labels[models]


class ClassifierTask:
    """The classifier as a `trainer.Task`: cross-entropy on the complete clouds of the train
    split, scored by the accuracy on ``cfg.eval_split``. A finished run is reloaded."""

    kind = "classifier"
    extends = ("steps",)
    curves = {"train": ["loss"], "val": ["accuracy"]}
    reload_at: int | None = None  # the config's step count, once `sidecars` has seen it

    def __init__(self, root: pathlib.Path, workdir: pathlib.Path):
        self.root, self.workdir = root, workdir

    def read_config(self, d: dict) -> ClassifierConfig:
        return read_config(d)

    def sidecars(self, cfg: ClassifierConfig, workdir: pathlib.Path) -> dict:
        self.reload_at = cfg.steps
        return {}

    def initial_state(self, cfg: ClassifierConfig):
        return create_train_state(cfg, jax.random.key(cfg.seed))

    def setup(self, cfg: ClassifierConfig, state, start: int) -> trainer.Plan:
        self.cfg = cfg
        self.train = load_packed(self.root, "train")
        self.models = training_models(self.train)
        self.items = _eval_items(self.root, cfg)
        meta = {
            "kind": "classifier",
            "config": C.to_dict(cfg),
            "data_root": str(self.root),
        }
        return trainer.Plan(state, start, cfg.steps, meta, batch_rows=cfg.batch_size)

    def make_step(self):
        return make_train_step(self.cfg)

    def batches(self, start: int) -> Iterator[dict]:
        return _batches(self.train, self.models, self.cfg, start)

    def evaluate(self, s, step: int) -> tuple[dict, float]:
        if self.items is None:
            return {}, 0.0
        cfg = self.cfg
        acc = accuracy(
            s.params, *self.items, n_points=cfg.n_points, batch_size=cfg.batch_size, seed=cfg.seed
        )
        return {"accuracy": acc}, 1.0 - acc

    def postfix(self, m: dict) -> dict:
        return {"loss": f"{m['loss']:.3f}", "acc": f"{m['accuracy']:.2f}"}

    def summary(self, state, wall_s: float) -> dict:
        rows = loop.read_metrics(self.workdir / "metrics.jsonl")
        last_train = ([r for r in rows if r["split"] == "train"] or [{}])[-1]
        last_eval = ([r for r in rows if r["split"] == "val"] or [{}])[-1]
        return {
            "step": int(state.step),
            "train_loss": last_train.get("loss"),
            "train_accuracy": last_train.get("accuracy"),
            "eval_accuracy": last_eval.get("accuracy"),
            "eval_split": self.cfg.eval_split,
            "wall_s": wall_s,
            "train_models": int(len(self.models)),
        }


def load_classifier(workdir: str | pathlib.Path):
    """(params, ClassifierConfig) of a finished or interrupted run in ``workdir``."""
    state, cfg = loop.load_run(
        workdir,
        read_config,
        lambda c: create_train_state(c, jax.random.key(0)),
        which="latest",
        what="a classifier run",
        hint="train one with train_classifier first",
    )
    return state.params, cfg


def read_config(d: dict) -> ClassifierConfig:
    names = {f.name for f in dataclasses.fields(ClassifierConfig)}
    return ClassifierConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names}
    )


# Command-line flags that override one ClassifierConfig field each.
OVERRIDES = (
    flags.Override(
        "--steps",
        "steps",
        flags.count(1),
        "override the preset's number of steps (may only grow on resume)",
    ),
)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(
        prog="train-classifier",
        description="Train the PointNet classifier of the paper's Table VII.",
    )
    p.add_argument("--config", default="cpu", choices=sorted(PRESETS))
    p.add_argument(
        "--data",
        default=None,
        help="dataset root in PCN layout (default: the embedded synthetic set)",
    )
    flags.add_run_flags(p, "runs/classifier-<config>")
    flags.add_overrides(p, OVERRIDES)
    args = p.parse_args(argv)
    cfg = flags.apply_overrides(preset(args.config), args, OVERRIDES, p)
    sharding.initialize(args.distributed)
    workdir = args.workdir or f"runs/classifier-{args.config}"

    def body():
        if args.data is None:
            from dpcgjax.data.build import ensure_dataset

            root = ensure_dataset()
        else:
            root = pathlib.Path(args.data).absolute()
        return train_classifier(cfg, root, workdir, flags.time_limit_s(args))

    _, metrics = trainer.command("train-classifier", workdir, body)
    print(json.dumps(metrics, indent=2))


if __name__ == "__main__":
    main()
