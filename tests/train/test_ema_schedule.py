"""The parameter EMA, a run continued at a step of its plan, and the cpu-fast preset."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax.train import ed, loop, states


def test_ema_update_is_the_moving_average():
    ema = {"a": jnp.array([1.0, 2.0]), "b": jnp.array(4.0)}
    new = {"a": jnp.array([3.0, 0.0]), "b": jnp.array(0.0)}
    got = ed.ema_update(ema, new, 0.75)
    np.testing.assert_allclose(got["a"], [1.5, 1.5])
    np.testing.assert_allclose(got["b"], 3.0)


def test_the_step_moves_the_ema_by_its_decay(tiny_ed_cfg):
    cfg = dataclasses.replace(tiny_ed_cfg, ema_decay=0.5)
    state = ed.create_train_state(cfg, jax.random.key(0))
    assert isinstance(state, ed.EMATrainState)
    before = jax.tree.map(np.asarray, state.params)
    r = np.random.default_rng(0)
    batch = {
        "partial": r.uniform(-0.4, 0.4, (cfg.batch_size, cfg.data.n_input, 3)).astype(np.float32),
        "complete": r.uniform(-0.4, 0.4, (cfg.batch_size, 512, 3)).astype(np.float32),
    }
    state, _ = ed.make_train_step(cfg)(state, batch)
    after = jax.tree.map(np.asarray, state.params)
    want = jax.tree.map(lambda a, b: 0.5 * a + 0.5 * b, before, after)
    jax.tree.map(np.testing.assert_allclose, jax.tree.map(np.asarray, state.ema_params), want)
    # Without an EMA the state is the plain TrainState, so older runs restore as they were.
    plain = ed.create_train_state(tiny_ed_cfg, jax.random.key(0))
    assert not isinstance(plain, ed.EMATrainState)


def test_a_run_serves_the_better_of_raw_and_ema():
    state = ed.EMATrainState(
        step=0, apply_fn=None, params="raw", tx=None, opt_state=None, ema_params="ema"
    )
    assert states.served_params(state, {"emd_x10": 0.6, "ema_emd_x10": 0.5}) == "ema"
    assert states.served_params(state, {"emd_x10": 0.5, "ema_emd_x10": 0.6}) == "raw"
    assert states.served_params(state, None) == "raw"
    assert ed.selection_score({"emd_x10": 0.6, "ema_emd_x10": 0.5}) == 0.5
    assert ed.selection_score({"emd_x10": 0.6}) == 0.6


def test_a_continued_run_goes_on_with_its_plan(tmp_path, tiny_ed_cfg, tiny_ed_run):
    cfg = dataclasses.replace(tiny_ed_cfg, init_from=str(tiny_ed_run), start_step=20, ema_decay=0.9)
    summary = ed.train_and_evaluate(cfg, tmp_path / "go-on")
    rows = [json.loads(x) for x in (tmp_path / "go-on" / "metrics.jsonl").read_text().splitlines()]
    train_steps = [r["step"] for r in rows if r["split"] == "train"]
    assert summary["step"] == cfg.num_steps
    assert min(train_steps) > 20  # no step of the plan before start_step was run again
    val = [r for r in rows if r["split"] == "val"][-1]
    assert {"emd_x10", "ema_emd_x10"} <= set(val)
    params, _ = ed.load_ed(tmp_path / "go-on")
    assert jax.tree.structure(params) == jax.tree.structure(
        ed.create_train_state(tiny_ed_cfg, jax.random.key(0)).params
    )


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"start_step": 5}, "needs init_from"),
        ({"start_step": 30, "init_from": "cpu"}, "start_step must be in"),
        ({"ema_decay": 1.0}, "ema_decay"),
        ({"ema_decay": 0.0}, "ema_decay"),
    ],
)
def test_bad_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(C.preset("tiny")[0], **kw)


def test_cpu_fast_is_the_cpu_model_with_the_cheaper_step():
    fast, cpu = C.preset("cpu-fast")[0], C.preset("cpu")[0]
    assert dataclasses.replace(fast.model, matmul_dtype="float32") == cpu.model
    assert fast.model.matmul_dtype == "bfloat16"
    assert fast.train_grid == 4
    assert fast.ema_decay is not None
    assert C.preset("cpu")[0].model.matmul_dtype == "float32"  # the tables' preset is unchanged


def test_a_continued_run_takes_the_plans_learning_rate_at_its_start_step(tiny_ed_cfg):
    """A fresh optimiser counts from 0; the continued run's rate is the plan's at start_step +
    count, ramped over the warm-up (a fresh Adam's first steps move every weight by the full
    rate), and the optimiser really applies it."""
    plan = dataclasses.replace(
        tiny_ed_cfg, num_steps=1000, lr=1e-3, lr_kind="cosine", warmup_steps=10,
        lr_decay_steps=1000, lr_min=1e-5,
    )  # fmt: skip
    full = loop.lr_schedule(1e-3, 1000, 0.5, kind="cosine", warmup_steps=10, lr_min=1e-5)
    go_on = loop.continued_schedule(full, 600, 10)
    for count in (0, 4, 9, 10, 200, 399):
        expected = float(full(600 + count)) * min(1.0, (count + 1) / 10)
        assert float(go_on(count)) == pytest.approx(expected, rel=1e-6)
    # Adam's first update is -lr for every weight with a nonzero gradient
    cfg = dataclasses.replace(plan, init_from="cpu", start_step=600)
    state = ed.create_train_state(cfg, jax.random.key(0))
    grads = jax.tree.map(jnp.ones_like, state.params)
    updates, _ = state.tx.update(grads, state.opt_state, state.params)
    step0 = float(full(600)) / 10
    for u in jax.tree.leaves(updates):
        np.testing.assert_allclose(np.asarray(u), -step0, rtol=1e-4)
    fresh = ed.create_train_state(plan, jax.random.key(0))  # a new run: the plan's own count 0
    updates, _ = fresh.tx.update(grads, fresh.opt_state, fresh.params)
    assert float(jax.tree.leaves(updates)[0].ravel()[0]) == pytest.approx(
        -float(full(0)), abs=1e-12
    )
