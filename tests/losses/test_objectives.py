"""Eq. 1 (the encoder-decoder objective) and eq. 4 (the generator's adversarial loss)."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from dpcgjax import config as C
from dpcgjax.losses.completion import ed_loss
from dpcgjax.losses.gan import generator_adversarial_loss
from dpcgjax.models.autoencoder import AutoEncoder, init_autoencoder


def test_eq4_is_bce_against_real():
    logits = np.array([[-3.0, 0.0, 2.5], [1.0, -0.5, 4.0]], np.float32)
    expected = np.mean(np.log1p(np.exp(-logits.astype(np.float64))))  # -log sigmoid(l)
    np.testing.assert_allclose(
        float(generator_adversarial_loss(jnp.asarray(logits))), expected, rtol=1e-6
    )


def test_eq1_dense_term_is_the_paper_chamfer_times_alpha():
    cfg = C.preset("tiny")[0].model
    params = init_autoencoder(cfg, jax.random.key(0), 64)
    apply_fn = AutoEncoder(cfg).apply
    rng = np.random.default_rng(0)
    batch = {
        "partial": rng.uniform(-0.4, 0.4, (2, 64, 3)).astype(np.float32),
        "complete": rng.uniform(-0.4, 0.4, (2, 256, 3)).astype(np.float32),
    }
    key = jax.random.key(1)
    l0, m0 = ed_loss(params, apply_fn, batch, 0.0, key, cfg.n_coarse)
    l2, m2 = ed_loss(params, apply_fn, batch, 2.0, key, cfg.n_coarse)
    dense = np.asarray(apply_fn({"params": params}, batch["partial"])["dense"])
    cd = np.mean(
        [
            cKDTree(g).query(d)[0].mean() + cKDTree(d).query(g)[0].mean()
            for d, g in zip(dense, batch["complete"])
        ]
    )
    np.testing.assert_allclose(float(l2 - l0), 2.0 * cd, rtol=1e-4)
    np.testing.assert_allclose(float(l0), float(m0["emd_coarse"]), rtol=1e-6)
    assert float(m0["emd_coarse"]) > 0
