import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.config import preset
from dpcgjax.models.generator import Generator

TINY_GAN = preset("tiny")[1]


def test_skip_structure_param_shapes_paper():
    cfg = preset("paper")[1]
    params = jax.eval_shape(Generator(cfg, 1024).init, jax.random.key(0), jnp.zeros((1, 1024)))[
        "params"
    ]
    shapes = {k: v["kernel"].shape for k, v in params.items()}
    assert shapes == {
        "fc1": (1024, 512),  # x -> V1
        "fc2": (512, 256),  # V1 -> V2
        "fc3": (256, 256),  # V2 -> V3
        "fc4": (512, 512),  # M1 = concat(V2, V3) -> V4
        "out": (1024, 1024),  # M2 = concat(V1, V4) -> G(x)
    }


def test_forward_matches_numpy_with_skips():
    x = jax.random.normal(jax.random.key(0), (3, 128))
    gen = Generator(TINY_GAN, 128)
    params = gen.init(jax.random.key(1), x)["params"]
    out = gen.apply({"params": params}, x)
    assert out.shape == (3, 128)

    def fc(name, h):
        return np.asarray(h) @ np.asarray(params[name]["kernel"]) + np.asarray(params[name]["bias"])

    def lrelu(h):
        return np.where(h > 0, h, 0.2 * h)

    v1 = lrelu(fc("fc1", x))
    v2 = lrelu(fc("fc2", v1))
    v3 = lrelu(fc("fc3", v2))
    v4 = lrelu(fc("fc4", np.concatenate([v2, v3], -1)))
    ref = fc("out", np.concatenate([v1, v4], -1))
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)
    assert float(out.min()) < 0  # linear output: it can reach negative GFV entries


def test_bad_input_raises():
    gen = Generator(TINY_GAN, 128)
    with pytest.raises(ValueError, match=r"\[B, D\]"):
        gen.init(jax.random.key(0), jnp.zeros((128,)))


def test_residual_generator_starts_as_the_identity_and_then_learns_an_offset():
    """residual=True: G(x) = x + F(x) with F's output layer zero, so that G(x) == x exactly at
    the start; once that layer is non-zero, G(x) - x is F's output layer applied to M2."""
    import dataclasses

    cfg = dataclasses.replace(TINY_GAN, residual=True)
    x = jax.random.normal(jax.random.key(0), (3, 128))
    gen = Generator(cfg, 128)
    params = gen.init(jax.random.key(1), x)["params"]
    np.testing.assert_array_equal(np.asarray(gen.apply({"params": params}, x)), np.asarray(x))
    rng = np.random.default_rng(0)
    out = dict(params["out"])
    out["kernel"] = jnp.asarray(rng.normal(size=out["kernel"].shape), jnp.float32)
    moved = {**params, "out": out}
    plain = Generator(TINY_GAN, 128).apply({"params": moved}, x)
    np.testing.assert_allclose(
        np.asarray(gen.apply({"params": moved}, x)), np.asarray(x + plain), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(ValueError, match="residual"):
        Generator(cfg, 64).init(jax.random.key(1), x)
