"""The train states of the encoder-decoder and the GAN, and finished runs loaded into them.

Below the trainers (`ed.py`, `gan.py` build their states here) and above the step loop:
what reads a finished run (`dpcgjax.runs`, the API, the experiments) needs a run's restore
target and its config, never a trainer. `dpcgjax.runs` is the public place of these names.
"""

from __future__ import annotations

import hashlib
import pathlib
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state

from dpcgjax import config as C
from dpcgjax.models.autoencoder import AutoEncoder
from dpcgjax.models.discriminator import Discriminator
from dpcgjax.models.generator import Generator
from dpcgjax.train import loop

# ---------------------------------------------------------------------------------------------
# The encoder-decoder (eq. 1).


class EMATrainState(train_state.TrainState):
    """A TrainState that also carries an exponential moving average of its parameters."""

    ema_params: Any = None


def copy_tree(tree):
    """Separate buffers: the train step donates the state, and a buffer cannot be donated twice."""
    return jax.tree.map(jnp.copy, tree)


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
    if cfg.start_step:  # a fresh optimiser goes on with the plan at start_step
        lr = loop.continued_schedule(lr, cfg.start_step, cfg.warmup_steps)
    if cfg.ema_decay is None:
        return train_state.TrainState.create(apply_fn=model.apply, params=params, tx=optax.adam(lr))
    return EMATrainState.create(
        apply_fn=model.apply, params=params, tx=optax.adam(lr), ema_params=copy_tree(params)
    )


def read_ed_config(d: dict) -> C.EDConfig:
    """The EDConfig of a run's `config.json`."""
    return C.from_dict(C.EDConfig, d)


def selection_score(metrics: dict) -> float:
    """The validation EMD that picks the best checkpoint: the better of raw and EMA."""
    return min(metrics["emd_x10"], metrics.get("ema_emd_x10", float("inf")))


def served_params(state, metrics: dict | None):
    """The parameters a run serves: the EMA's where its validation EMD was the lower."""
    if not isinstance(state, EMATrainState) or metrics is None:
        return state.params
    # The EMA is served exactly where it is what picked the checkpoint.
    return state.ema_params if selection_score(metrics) < metrics["emd_x10"] else state.params


def validation_at(workdir: str | pathlib.Path, step: int) -> dict | None:
    """The validation row the run logged at `step` (None if there is none)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    if not path.exists():
        return None
    rows = loop.read_metrics(path, drop_torn=True)
    return next((r for r in rows if r.get("split") == "val" and r.get("step") == step), None)


def load_ed_state(workdir: str | pathlib.Path, which: str = "best"):
    """(TrainState, EDConfig) of a trained encoder-decoder run; `which` is "best" or "latest"."""
    return loop.load_run(
        workdir,
        read_ed_config,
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


# ---------------------------------------------------------------------------------------------
# The GAN in global-feature space (eqs. 2-6).


class GANState(flax.struct.PyTreeNode):
    g: train_state.TrainState
    d: train_state.TrainState
    step: jnp.ndarray


def params_digest(params) -> str:
    """SHA-256 of a parameter tree (paths, dtypes, shapes and bytes): the frozen encoder-decoder
    a GAN run trains on, recorded in its `ed.json` so a resume on other weights is refused."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def create_gan_state(cfg: C.GANConfig, dim: int, rng: jax.Array) -> GANState:
    """G and D with Adam (paper IV-A2) on `dim`-sized global features."""
    kg, kd = jax.random.split(rng)
    gen, disc = Generator(cfg, dim), Discriminator(cfg)
    x = jnp.zeros((1, dim), jnp.float32)
    g_params = gen.init(kg, x)["params"]
    d_params = disc.init(kd, x, x)["params"]
    tx = lambda: optax.adam(cfg.lr, b1=cfg.b1, b2=cfg.b2)  # paper IV-A2
    return GANState(
        g=train_state.TrainState.create(apply_fn=gen.apply, params=g_params, tx=tx()),
        d=train_state.TrainState.create(apply_fn=disc.apply, params=d_params, tx=tx()),
        step=jnp.zeros((), jnp.int32),
    )


def pairs_per_step(cfg: C.GANConfig) -> int:
    """D sees d_steps minibatches of batch_size pairs per step (an epoch shows each pair once)."""
    return cfg.batch_size * cfg.d_steps


def read_gan_config(d: dict) -> C.GANConfig:
    """The GANConfig of a run's `config.json`."""
    return C.from_dict(C.GANConfig, d)


def load_gan(workdir: str | pathlib.Path, dim: int, which: str = "best"):
    """(g_params, GANConfig) of a trained GAN run."""
    state, cfg = loop.load_run(
        workdir,
        read_gan_config,
        lambda c: create_gan_state(c, dim, jax.random.key(0)),
        which=which,
        what="a GAN run",
        hint="run `make train-gan` first",
    )
    return state.g.params, cfg
