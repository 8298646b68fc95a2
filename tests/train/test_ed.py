"""Encoder-decoder pipeline: schedule, one compile, overfitting, resume bit for bit."""

import dataclasses

import jax
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax.train import ed, loop


def _shapes(n: int, rng: np.random.Generator) -> np.ndarray:
    """Four analytic surfaces in the unit cube: sphere, box, torus, cylinder. [4, n, 3]."""
    u = rng.normal(size=(n, 3))
    sphere = 0.4 * u / np.linalg.norm(u, axis=1, keepdims=True)
    box = rng.uniform(-0.4, 0.4, size=(n, 3))
    face = rng.integers(0, 3, n)
    box[np.arange(n), face] = np.sign(rng.uniform(-1, 1, n)) * 0.4
    a, b = rng.uniform(0, 2 * np.pi, (2, n))
    torus = np.stack(
        [(0.3 + 0.1 * np.cos(b)) * np.cos(a), 0.1 * np.sin(b), (0.3 + 0.1 * np.cos(b)) * np.sin(a)],
        1,
    )
    h = rng.uniform(-0.45, 0.45, n)
    cyl = np.stack([0.2 * np.cos(a), h, 0.2 * np.sin(a)], 1)
    return np.stack([sphere, box, torus, cyl]).astype(np.float32)


def _tiny(**kw) -> C.EDConfig:
    cfg, _ = C.preset("tiny")
    return dataclasses.replace(cfg, **kw)


def test_alpha_schedule_steps():
    cfg, _ = C.preset("paper")
    sched = ed.alpha_schedule(cfg)
    got = [float(sched(s)) for s in (0, 9_999, 10_000, 19_999, 20_000, 49_999, 50_000, 80_000)]
    assert got == pytest.approx([0.01, 0.01, 0.1, 0.1, 0.5, 0.5, 1.0, 1.0])


def _batch(cfg, rng):
    full = _shapes(cfg.n_gt, rng)
    partial = full[:, full[0, :, 0].argsort()[: cfg.data.n_input]]  # any fixed subset
    return {"partial": partial, "complete": full}


def test_train_step_compiles_once():
    cfg = _tiny()
    rng = np.random.default_rng(0)
    state = ed.create_train_state(cfg, jax.random.key(0))
    step = ed.make_train_step(cfg)
    batches = [_batch(cfg, rng) for _ in range(3)]
    with loop.count_compilations() as names:
        for b in batches:
            state, metrics = step(state, b)
        jax.block_until_ready(metrics)
    assert len([n for n in names if "train_step" in n]) == 1
    assert np.isfinite(float(metrics["loss"]))


def _eq1(state, batch, n_coarse):
    """Eq. 1 with the accurate EMD (the metric) against a fixed GT subset, alpha = 1."""
    from dpcgjax.losses import chamfer, emd

    out = state.apply_fn({"params": state.params}, batch["partial"])
    gt = batch["complete"]
    return float(
        np.mean(emd(np.asarray(out["coarse"]), gt[:, :n_coarse]))
        + np.mean(chamfer(np.asarray(out["dense"]), gt))
    )


def test_overfits_four_clouds(xla_optimized):
    """Training drives eq. 1 down at least 5x on 4 clouds.

    Measured with the accurate EMD: the training readout (entropic, eps ~3 % of the diameter)
    is biased upwards by about 0.1-0.15 at this size, so its own value floors early while the
    true objective keeps falling. A coarse set of 512 keeps the floor of the random-subset EMD
    low enough to show the fit.
    """
    cfg = _tiny(
        model=dataclasses.replace(C.preset("tiny")[0].model, n_coarse=512),
        alpha_boundaries=(10_000, 20_000, 30_000),
        alpha_values=(1.0,) * 4,
        lr=3e-3,
        n_gt=1024,
    )
    full = _shapes(1024, np.random.default_rng(1))
    batch = {"partial": full[:, :128], "complete": full}
    state = ed.create_train_state(cfg, jax.random.key(0))
    step = ed.make_train_step(cfg)
    before = _eq1(state, batch, 512)
    for _ in range(100):  # the ratio is past 6x by 100 steps (5.7x at 80, 7.2x at 150)
        state, m = step(state, batch)
    after = _eq1(state, batch, 512)
    assert np.isfinite(float(m["loss"]))
    assert after < before / 5, (before, after)


def _leaves_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_train_and_evaluate_writes_everything(tiny_ed_run):
    assert loop.has_checkpoint(tiny_ed_run)
    for name in ("config.json", "metrics.jsonl", "curves.png", "summary.json"):
        assert (tiny_ed_run / name).exists(), name
    assert (tiny_ed_run / "best").exists()
    rows = loop.read_metrics(tiny_ed_run / "metrics.jsonl")
    val = [r for r in rows if r["split"] == "val"]
    assert val and set(val[-1]["per_category"]) == {"airplane", "chair", "table"}
    assert np.isfinite(val[-1]["emd_x10"])


def test_resume_is_bit_for_bit(tmp_path, tiny_ed_cfg, tiny_ed_run):
    """Stop after 10 steps, resume to the end: same parameters and losses as one straight run."""
    short = dataclasses.replace(tiny_ed_cfg, num_steps=10)
    ed.train_and_evaluate(short, tmp_path)
    ed.train_and_evaluate(tiny_ed_cfg, tmp_path)
    resumed, _ = ed.load_ed(tmp_path, which="latest")
    straight, _ = ed.load_ed(tiny_ed_run, which="latest")
    _leaves_equal(resumed, straight)
    loss = lambda d: [
        (r["step"], r["loss"])
        for r in loop.read_metrics(d / "metrics.jsonl")
        if r["split"] == "train"
    ]
    assert loss(tmp_path) == loss(tiny_ed_run)


def test_refuses_to_resume_a_different_model(tmp_path, tiny_ed_cfg):
    short = dataclasses.replace(tiny_ed_cfg, num_steps=2, eval_every=2, ckpt_every=2)
    ed.train_and_evaluate(short, tmp_path)
    other = dataclasses.replace(short, model=dataclasses.replace(short.model, n_coarse=16))
    with pytest.raises(ValueError, match="model.n_coarse is 32 there, 16 here"):
        ed.train_and_evaluate(other, tmp_path)
