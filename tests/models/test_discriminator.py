import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.config import preset
from dpcgjax.models.discriminator import Discriminator

TINY_GAN = preset("tiny")[1]


def test_equals_explicit_loop_over_chunks():
    d = TINY_GAN.chunk
    x = jax.random.normal(jax.random.key(0), (3, 4 * d))
    y = jax.random.normal(jax.random.key(1), (3, 4 * d))
    disc = Discriminator(TINY_GAN)
    params = disc.init(jax.random.key(2), x, y)["params"]
    logits = np.asarray(disc.apply({"params": params}, x, y))
    assert logits.shape == (3, 4)
    p = params["mlp"]
    n_layers = len(TINY_GAN.disc_mlp) + 1
    for b in range(3):
        for i in range(4):
            h = np.concatenate(
                [np.asarray(x[b, i * d : (i + 1) * d]), np.asarray(y[b, i * d : (i + 1) * d])]
            )
            for j in range(n_layers):
                h = h @ np.asarray(p[f"dense_{j}"]["kernel"]) + np.asarray(p[f"dense_{j}"]["bias"])
                if j < n_layers - 1:
                    h = np.where(h > 0, h, 0.2 * h)
            np.testing.assert_allclose(logits[b, i], h[0], rtol=1e-4, atol=1e-5)


def test_paper_shapes():
    cfg = preset("paper")[1]
    x = jnp.zeros((2, 1024))
    logits, variables = jax.eval_shape(
        lambda a: Discriminator(cfg).init_with_output(jax.random.key(0), a, a), x
    )
    assert logits.shape == (2, 8)
    assert variables["params"]["mlp"]["dense_0"]["kernel"].shape == (256, 128)


def test_chunk_must_divide_vector():
    x = jnp.zeros((2, 100))
    with pytest.raises(ValueError, match="multiple of the chunk size d=32"):
        Discriminator(TINY_GAN).init(jax.random.key(0), x, x)
    with pytest.raises(ValueError, match="y must have shape"):
        Discriminator(TINY_GAN).init(jax.random.key(0), jnp.zeros((2, 64)), jnp.zeros((2, 96)))
