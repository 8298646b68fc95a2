"""bfloat16 matmuls: values and gradients against float32, and the model built either way."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax.models.autoencoder import AutoEncoder
from dpcgjax.models.layers import (
    MIN_LOW_PRECISION_CONTRACTION,
    batched_matmul,
    bfloat16_dot_general,
    dot_general_for,
    matmul,
)

# bfloat16 keeps 8 mantissa bits: a rounding of 2^-9 per input, so a few 1e-3 on a product.
BF16_RTOL = 1.5e-2


def _rel(a, b) -> float:
    return float(jnp.abs(a - b).max() / jnp.abs(b).max())


def _data(*shapes, seed=0):
    r = np.random.default_rng(seed)
    return [jnp.asarray(r.normal(size=s), jnp.float32) for s in shapes]


def _cast_reference(a, b, dims):
    """The same bfloat16 forward, differentiated by autodiff through the casts."""
    return jax.lax.dot_general(
        a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), dims, preferred_element_type=jnp.float32
    )


@pytest.mark.parametrize("case", ["mm", "bmm", "bmm_t"])
def test_values_and_gradients_match_float32_and_the_cast_reference(case):
    if case == "mm":
        a, b = _data((64, 48), (48, 40))
        dims = (((1,), (0,)), ((), ()))

        def f(dot):
            return lambda a, b: matmul(a, b, dot)
    else:
        transpose_b = case == "bmm_t"
        a, b = _data((2, 30, 48), (2, 36, 48) if transpose_b else (2, 48, 36))
        dims = ((2,), (2 if transpose_b else 1,)), ((0,), (0,))

        def f(dot):
            return lambda a, b: batched_matmul(a, b, dot, transpose_b=transpose_b)

    w = _data(f(jax.lax.dot_general)(a, b).shape, seed=1)[0]

    def loss(fn):
        return lambda a, b: jnp.sum(w * fn(a, b) ** 2)

    mixed = f(bfloat16_dot_general)
    assert mixed(a, b).dtype == jnp.float32
    assert _rel(mixed(a, b), f(jax.lax.dot_general)(a, b)) < BF16_RTOL
    g_mixed = jax.grad(loss(mixed), (0, 1))(a, b)
    g_f32 = jax.grad(loss(f(jax.lax.dot_general)), (0, 1))(a, b)
    g_cast = jax.grad(loss(lambda a, b: _cast_reference(a, b, dims)), (0, 1))(a, b)
    for got, f32, cast in zip(g_mixed, g_f32, g_cast):
        assert got.dtype == jnp.float32
        assert _rel(got, f32) < BF16_RTOL
        assert _rel(got, cast) < BF16_RTOL


def test_the_weight_gradient_is_not_rounded_to_bfloat16():
    x, w = _data((256, 64), (64, 32))
    g = jax.grad(lambda w: jnp.sum(matmul(x, w, bfloat16_dot_general) ** 2))(w)
    # Autodiff through the casts returns gradients that are exactly bfloat16 values.
    assert not bool(jnp.all(g.astype(jnp.bfloat16).astype(jnp.float32) == g))


def test_short_contractions_stay_float32():
    k = MIN_LOW_PRECISION_CONTRACTION - 1
    x, w = _data((100, k), (k, 8))
    np.testing.assert_array_equal(matmul(x, w, bfloat16_dot_general), matmul(x, w))


def test_gradient_matches_finite_differences():
    # Inputs that bfloat16 holds exactly and a quadratic loss: the forward is exact and the
    # central difference of a quadratic has no truncation error, so only the backward's
    # rounding of the cotangent (2^-9) separates the two.
    r = np.random.default_rng(0)
    x = jnp.asarray(r.integers(-8, 9, (64, 32)) / 8, jnp.float32)
    w = jnp.asarray(r.integers(-8, 9, (32, 16)) / 64, jnp.float32)
    d = jnp.asarray(r.integers(-4, 5, (32, 16)) / 64, jnp.float32)
    c = jnp.asarray(r.normal(size=(64, 16)), jnp.float32)

    def loss(w):
        return jnp.sum(c * matmul(x, w, bfloat16_dot_general) ** 2)

    h = 0.25
    fd = (loss(w + h * d) - loss(w - h * d)) / (2 * h)
    assert float(jnp.vdot(jax.grad(loss)(w), d)) == pytest.approx(float(fd), rel=1e-2)


def test_unknown_dtype_is_refused():
    with pytest.raises(ValueError, match="matmul_dtype"):
        dot_general_for("float16")
    with pytest.raises(ValueError, match="matmul_dtype"):
        C.ModelConfig(matmul_dtype="fp8")


@pytest.mark.parametrize("decoder", ["ndpc", "topnet", "folding"])
def test_the_same_weights_run_in_either_precision(decoder):
    from dpcgjax.models.baselines import with_decoder

    cfg = with_decoder(C.preset("tiny")[0].model, decoder)
    points = _data((2, 128, 3))[0] * 0.2
    params = AutoEncoder(cfg).init(jax.random.key(0), points)["params"]
    mixed = dataclasses.replace(cfg, matmul_dtype="bfloat16")
    assert jax.tree.structure(AutoEncoder(mixed).init(jax.random.key(0), points)["params"]) == (
        jax.tree.structure(params)
    )
    out32 = AutoEncoder(cfg).apply({"params": params}, points)["dense"]
    out16 = AutoEncoder(mixed).apply({"params": params}, points)["dense"]
    assert out16.dtype == jnp.float32
    # Several chained matmuls (two folds of three layers for FoldingNet): a few 1e-3 each.
    assert float(jnp.abs(out16 - out32).max()) < 0.05 * float(jnp.abs(out32).max())
