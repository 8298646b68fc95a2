import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial import cKDTree

from dpcgjax.config import preset
from dpcgjax.models.decoder import Decoder, grid_2d, knn_indices
from dpcgjax.models.layers import ConcatDense

TINY = preset("tiny")[0].model


def _np_mlp(p, x, relu_last=False):
    """Numpy shared MLP over params {'dense_0': {...}, ...}."""
    n = len(p)
    for i in range(n):
        x = x @ np.asarray(p[f"dense_{i}"]["kernel"]) + np.asarray(p[f"dense_{i}"]["bias"])
        if i < n - 1 or relu_last:
            x = np.maximum(x, 0.0)
    return x


def _naive_dense_first_layer(p, grid, local, coarse, gfv):
    """W . concat(grid, L, C, G) + b with the concatenation built: [B, M * g^2, C1].

    grid [g^2, 2], local [B, M, Lc], coarse [B, M, 3], gfv [B, D].
    """
    b, m, _ = coarse.shape
    gg = grid.shape[0]
    feats = np.concatenate(
        [
            np.broadcast_to(grid[None, None], (b, m, gg, 2)),
            np.broadcast_to(local[:, :, None], (b, m, gg, local.shape[-1])),
            np.broadcast_to(coarse[:, :, None], (b, m, gg, 3)),
            np.broadcast_to(gfv[:, None, None], (b, m, gg, gfv.shape[-1])),
        ],
        axis=-1,
    ).reshape(b, m * gg, -1)
    return feats @ np.asarray(p["kernel"]) + np.asarray(p["bias"])


def _np_local_features(p, coarse, k):
    out = []
    for c in coarse:
        _, idx = cKDTree(c).query(c, k=k)
        rel = c[idx] - c[:, None]
        out.append(_np_mlp(p, rel, relu_last=True).max(axis=1))
    return np.stack(out)


@functools.lru_cache
def _init(cfg, b=2, seed=0):
    gfv = jax.random.normal(jax.random.key(seed + 1), (b, cfg.gfv_dim))
    params = jax.jit(Decoder(cfg).init)(jax.random.key(seed), gfv)["params"]
    return params, gfv


def test_shapes_tiny_and_paper():
    params, gfv = _init(TINY)
    coarse, dense = jax.jit(Decoder(TINY).apply)({"params": params}, gfv)
    assert coarse.shape == (2, TINY.n_coarse, 3) and dense.shape == (2, TINY.n_dense, 3)
    paper = preset("paper")[0].model
    coarse, dense = jax.eval_shape(
        lambda g: Decoder(paper).init_with_output(jax.random.key(0), g)[0], jnp.zeros((2, 1024))
    )
    assert coarse.shape == (2, 1024, 3) and dense.shape == (2, 16384, 3)


def test_factorised_first_layer_equals_naive_concatenation():
    rng = np.random.default_rng(0)
    b, m, gg, lc, d = 2, 5, 4, 6, 7
    grid = np.asarray(grid_2d(2, 2, 0.05))
    local, coarse, gfv = (
        rng.normal(size=(b, m, lc)),
        rng.normal(size=(b, m, 3)),
        rng.normal(size=(b, d)),
    )
    layer = ConcatDense(9)
    args = (grid[None, None], local[:, :, None], coarse[:, :, None], gfv[:, None, None])
    p = layer.init(jax.random.key(0), *args)["params"]
    p = {"kernel": p["kernel"], "bias": jnp.asarray(rng.normal(size=9))}  # a non-zero bias too
    fact = np.asarray(layer.apply({"params": p}, *args)).reshape(b, m * gg, 9)
    np.testing.assert_allclose(
        fact, _naive_dense_first_layer(p, grid, local, coarse, gfv), rtol=1e-5, atol=1e-5
    )


def test_decoder_matches_naive_numpy_forward():
    """The whole N-DPC decoder against numpy: cKDTree grouping, a built concatenation, tiling."""
    params, gfv = _init(TINY)
    coarse, dense = (np.asarray(a) for a in Decoder(TINY).apply({"params": params}, gfv))
    ref_coarse = _np_mlp(params["coarse"]["mlp"], np.asarray(gfv)).reshape(coarse.shape)
    np.testing.assert_allclose(coarse, ref_coarse, rtol=1e-4, atol=1e-5)
    local = _np_local_features(params["local"]["mlp"], ref_coarse, TINY.local_k)
    g = TINY.grid_size
    s = TINY.grid_scale
    grid = np.array([[u, v] for u in np.linspace(-s, s, g) for v in np.linspace(-s, s, g)])
    h = np.maximum(
        _naive_dense_first_layer(params["fold"]["first"], grid, local, ref_coarse, np.asarray(gfv)),
        0,
    )
    ref_dense = _np_mlp(params["fold"]["rest"], h) + np.repeat(ref_coarse, g * g, axis=1)
    np.testing.assert_allclose(dense, ref_dense, rtol=1e-4, atol=1e-5)


def test_knn_matches_ckdtree():
    pts = np.random.default_rng(1).normal(size=(2, 40, 3)).astype(np.float32)
    idx = np.asarray(knn_indices(jnp.asarray(pts), 5))
    for b in range(2):
        _, ref = cKDTree(pts[b]).query(pts[b], k=5)
        np.testing.assert_array_equal(np.sort(idx[b], axis=1), np.sort(ref, axis=1))
        assert (idx[b][:, 0] == np.arange(40)).all()


def test_gradients_match_finite_differences():
    with jax.enable_x64(True):
        params, gfv = _init(TINY, b=1)
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)
        w = jax.random.normal(jax.random.key(3), (1, TINY.n_dense, 3), jnp.float64)

        @jax.jit
        def f(g):
            coarse, dense = Decoder(TINY).apply({"params": params}, g)
            return jnp.sum(dense * w) + jnp.sum(coarse)

        check_grads(
            f,
            (jnp.asarray(gfv, jnp.float64),),
            order=1,
            modes=["rev"],
            eps=1e-5,
            atol=1e-6,
            rtol=1e-5,
        )


def test_local_features_carry_gradient_to_coarse_head():
    # The grouping indices have no gradient, but the gathered coordinates do.
    params, gfv = _init(TINY)

    def loss(p):
        return jnp.sum(Decoder(TINY).apply({"params": p}, gfv)[1] ** 2)

    grads = jax.jit(jax.grad(loss))(params)
    assert float(jnp.abs(grads["local"]["mlp"]["dense_0"]["kernel"]).sum()) > 0
    assert float(jnp.abs(grads["coarse"]["mlp"]["dense_2"]["kernel"]).sum()) > 0


def test_bad_gfv_raises():
    params, gfv = _init(TINY)
    with pytest.raises(ValueError, match=r"gfv must have shape \[B, 128\]"):
        Decoder(TINY).apply({"params": params}, gfv[:, :10])
    with pytest.raises(ValueError, match="gfv must have shape"):
        Decoder(TINY).apply({"params": params}, gfv[0])


def test_local_k_larger_than_coarse_raises():
    cfg = dataclasses.replace(TINY, local_k=TINY.n_coarse + 1)
    with pytest.raises(ValueError, match="local_k must be in"):
        Decoder(cfg).init(jax.random.key(0), jnp.zeros((1, cfg.gfv_dim)))


def test_grid_subset_folds_exactly_those_offsets_of_the_full_output():
    params, gfv = _init(TINY)
    dec = Decoder(TINY)
    coarse, dense = dec.apply({"params": params}, gfv)
    gg = TINY.grid_size**2
    idx = jnp.array([0, gg - 1] if gg > 1 else [0])
    sub_coarse, sub = dec.apply({"params": params}, gfv, idx)
    full = np.asarray(dense).reshape(gfv.shape[0], TINY.n_coarse, gg, 3)
    np.testing.assert_array_equal(np.asarray(sub_coarse), np.asarray(coarse))
    np.testing.assert_allclose(
        np.asarray(sub).reshape(gfv.shape[0], TINY.n_coarse, len(idx), 3),
        full[:, :, np.asarray(idx)],
        rtol=1e-5,
        atol=1e-6,
    )
