"""Finished runs: the models a training run or a weights file holds, and a weights file
written back as runs.

`load_models` reads a weights file (a shipped name or a path), a GAN run (its ED run found
through `ed.json`) or an encoder-decoder run into (ed_params, ed_cfg, g_params, gan_cfg);
`weights_to_runs` is the inverse of `dpcgjax export-weights`; `load_ed`, `load_ed_state` and
`load_gan` read one run. Below the trainers and the API: a run's restore target is its model's
state (`dpcgjax.train.states`), never a trainer.
"""

from __future__ import annotations

import json
import os
import pathlib

import jax

from dpcgjax import config as C
from dpcgjax.data.build import build_root
from dpcgjax.train import loop
from dpcgjax.train.states import (
    create_gan_state,
    create_train_state,
    pairs_per_step,
    params_digest,
)
from dpcgjax.train.states import load_ed as load_ed
from dpcgjax.train.states import load_ed_state as load_ed_state
from dpcgjax.train.states import load_gan as load_gan
from dpcgjax.train.states import read_ed_config as read_ed_config
from dpcgjax.weights_format import load_weights, resolve_checkpoint


def load_models(path: str | pathlib.Path):
    """(ed_params, ed_cfg, g_params or None, gan_cfg or None) of a weights file, a GAN run
    directory (its ED run is found through `ed.json`) or an ED run directory."""
    path = resolve_checkpoint(path)
    if path.suffix == ".npz":
        return load_weights(path)
    if (path / "ed.json").exists():  # a GAN run
        ed_params, ed_cfg = load_ed(json.loads((path / "ed.json").read_text())["ed_workdir"])
        g_params, gan_cfg = load_gan(path, ed_cfg.model.gfv_dim)
        return ed_params, ed_cfg, g_params, gan_cfg
    ed_params, ed_cfg = load_ed(path)
    return ed_params, ed_cfg, None, None


def data_root(ed_cfg: C.EDConfig) -> str:
    """The absolute data folder that a GAN trained on this encoder-decoder reads and records in
    its `ed.json`: the config's root, or the default build of its size and seed."""
    data = ed_cfg.data
    return os.path.abspath(data.root or build_root(data.per_category, data.seed))


def weights_to_runs(
    path: str | pathlib.Path, ed_dir: str | pathlib.Path, gan_dir: str | pathlib.Path | None = None
) -> dict:
    """Writes a weights file back as finished training runs (the inverse of `save_weights`), so
    that what reads runs (the experiments, a GAN on this encoder) can use the shipped models.

    The runs hold the (float16-rounded) parameters with fresh optimiser moments, at the step
    where the preset's training ends; `summary.json` says they were imported, not trained here.
    """
    path = resolve_checkpoint(path)
    ed_params, ed_cfg, g_params, gan_cfg = load_weights(path)
    note = {
        "imported_from": str(path.absolute()),
        "note": "parameters from a weights file (float16); not trained in this workdir",
    }
    written = {}

    def write(workdir, state, cfg, meta):
        workdir = pathlib.Path(workdir)
        if loop.has_checkpoint(workdir):
            raise FileExistsError(
                f"{workdir} already holds a run; pick another folder or delete it"
            )
        ckpts = loop.Checkpoints(workdir, keep=cfg.keep)
        ckpts.save(int(state.step), state, meta, force=True)
        ckpts.close()
        # through a temporary file renamed over the old one: a link planted there is replaced
        loop.write_text_atomic(workdir / "config.json", loop.config_json(cfg))
        loop.write_text_atomic(
            workdir / "summary.json", json.dumps({"step": int(state.step), **note}, indent=2)
        )
        written[meta["kind"]] = workdir

    state = create_train_state(ed_cfg, jax.random.key(0))
    state = state.replace(params=ed_params, step=ed_cfg.num_steps)  # load_weights gives float32
    write(ed_dir, state, ed_cfg, {"kind": "ed", "config": C.to_dict(ed_cfg), **note})
    if gan_dir is not None:
        if g_params is None:
            raise ValueError(f"{path} holds no generator; import it without a GAN folder")
        gstate = create_gan_state(gan_cfg, ed_cfg.model.gfv_dim, jax.random.key(gan_cfg.seed))
        # The step where the preset ends: known when the pairs are capped (max_pairs), else 0.
        steps = 0
        if gan_cfg.max_pairs:
            per_epoch = loop.steps_per_epoch(gan_cfg.max_pairs, pairs_per_step(gan_cfg))
            steps = gan_cfg.epochs * per_epoch
        gstate = gstate.replace(
            g=gstate.g.replace(params=g_params, step=steps),
            step=jax.numpy.asarray(steps, jax.numpy.int32),
        )
        write(gan_dir, gstate, gan_cfg, {"kind": "gan", "config": C.to_dict(gan_cfg), **note})
        loop.write_text_atomic(
            pathlib.Path(gan_dir) / "ed.json",
            json.dumps(
                {
                    "ed_workdir": str(pathlib.Path(ed_dir).absolute()),
                    # what a GAN trained here records, so that going on with it is not refused
                    "data_root": data_root(ed_cfg),
                    "ed_params_sha256": params_digest(ed_params),
                }
            ),
        )
    return written
