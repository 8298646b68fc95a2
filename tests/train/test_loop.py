"""The shared loop machinery: compile counting, checkpoints, metrics log, Ctrl-C saving."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax.training import train_state

from dpcgjax.train import loop


def _state(seed=0):
    params = {"w": jax.random.normal(jax.random.key(seed), (4, 3)), "b": jnp.zeros(3)}
    return train_state.TrainState.create(apply_fn=None, params=params, tx=optax.adam(1e-2))


def _step(state, batch):
    def loss(p):
        return jnp.mean((batch @ p["w"] + p["b"]) ** 2)

    g = jax.grad(loss)(state.params)
    return state.apply_gradients(grads=g), {"loss": loss(state.params)}


def test_count_compilations_sees_each_new_shape():
    def double_plus_one(x):
        return x * 2 + 1

    f = jax.jit(double_plus_one)
    a, b, c = jnp.ones(3), jnp.zeros(3), jnp.ones(4)
    with loop.count_compilations() as names:
        f(a)
        f(b)
        f(c)
    assert [n for n in names if "double_plus_one" in n] == ["jit(double_plus_one)"] * 2


def test_checkpoint_round_trip_latest_and_best(tmp_path):
    state = _state()
    state, _ = jax.jit(_step)(state, jnp.ones((2, 4)))
    ck = loop.Checkpoints(tmp_path, keep=2)
    ck.save(1, state, {"note": "x"})
    ck.save_best(1, state, {"note": "x"}, score=0.5)
    restored, meta = ck.restore(_state(seed=1))
    assert meta == {"note": "x"}
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    best, _ = ck.restore(_state(seed=1), which="best")
    np.testing.assert_array_equal(np.asarray(best.params["w"]), np.asarray(state.params["w"]))
    ck.close()


def test_best_keeps_lowest_score(tmp_path):
    ck = loop.Checkpoints(tmp_path, keep=3)
    s = _state()
    for step, score in [(1, 0.9), (2, 0.3), (3, 0.7)]:
        s2 = s.replace(step=jnp.asarray(step))
        ck.save_best(step, s2, {}, score)
    assert ck.best.best_step() == 2
    ck.close()


def test_metrics_log_drops_rows_past_resume(tmp_path):
    path = tmp_path / "m.jsonl"
    log = loop.MetricsLog(path)
    for s in (10, 20, 30):
        log.write(s, "train", {"loss": np.float32(s)})
    log2 = loop.MetricsLog(path, resume_step=20)
    log2.write(30, "train", {"loss": 3.0})
    rows = loop.read_metrics(path)
    assert [r["step"] for r in rows] == [10, 20, 30]
    assert rows[-1]["loss"] == 3.0


def test_keyboard_interrupt_saves_then_resumes_identically(tmp_path):
    data = [jax.random.normal(jax.random.key(i), (2, 4)) for i in range(12)]
    step_fn = jax.jit(_step)
    spec = loop.LoopSpec(
        num_steps=12, batch_size=2, ckpt_every=100, eval_every=100, meta={}, postfix=lambda m: {}
    )
    evaluate = lambda s, step: ({"score": 0.0}, 0.0)

    def interrupted(start):
        for i in range(start, 12):
            if i == 5:
                raise KeyboardInterrupt
            yield data[i]

    ck = loop.Checkpoints(tmp_path / "a")
    log = loop.MetricsLog(tmp_path / "a" / "m.jsonl")
    with pytest.raises(KeyboardInterrupt):
        loop.run_loop(spec, _state(), 0, step_fn, interrupted(0), evaluate, ck, log)
    ck = loop.Checkpoints(tmp_path / "a")
    assert ck.latest_step() == 5
    resumed, _ = ck.restore(_state())
    assert int(resumed.step) == 5
    final = loop.run_loop(spec, resumed, 5, step_fn, iter(data[5:]), evaluate, ck, log)
    ck.close()

    straight = loop.run_loop(
        spec,
        _state(),
        0,
        step_fn,
        iter(data),
        evaluate,
        loop.Checkpoints(tmp_path / "b"),
        loop.MetricsLog(tmp_path / "b" / "m.jsonl"),
    )
    for a, b in zip(jax.tree.leaves(final.params), jax.tree.leaves(straight.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
