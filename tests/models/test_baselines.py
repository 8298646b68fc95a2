import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.config import DECODERS, preset
from dpcgjax.models.baselines import (
    grid_shape,
    make_decoder,
    strided_coarse,
    tree_degrees,
    with_decoder,
)

TINY = preset("tiny")[0].model
PAPER = preset("paper")[0].model


@pytest.mark.parametrize("name", DECODERS)
def test_every_decoder_gives_coarse_and_dense(name):
    cfg = with_decoder(TINY, name)
    dec = make_decoder(cfg)
    gfv = jax.random.normal(jax.random.key(0), (2, cfg.gfv_dim))
    (coarse, dense), variables = jax.jit(dec.init_with_output)(jax.random.key(1), gfv)
    assert coarse.shape == (2, cfg.n_coarse, 3)
    assert dense.shape == (2, cfg.n_dense, 3)
    assert np.isfinite(np.asarray(dense)).all()
    # Different clouds decode differently (the GFV is used).
    assert np.abs(np.asarray(dense[0] - dense[1])).max() > 1e-4
    if name in ("fc", "folding", "topnet"):
        np.testing.assert_array_equal(coarse, dense[:, :: cfg.grid_size**2])


@pytest.mark.parametrize("name", DECODERS)
def test_paper_sizes_by_eval_shape(name):
    cfg = with_decoder(PAPER, name)
    coarse, dense = jax.eval_shape(
        lambda g: make_decoder(cfg).init_with_output(jax.random.key(0), g)[0], jnp.zeros((2, 1024))
    )
    assert coarse.shape == (2, 1024, 3) and dense.shape == (2, 16384, 3)


def test_pcn_is_ndpc_without_local_features():
    gfv = jnp.zeros((1, TINY.gfv_dim))
    ndpc = jax.eval_shape(make_decoder(TINY).init, jax.random.key(0), gfv)["params"]
    pcn = jax.eval_shape(make_decoder(with_decoder(TINY, "pcn")).init, jax.random.key(0), gfv)[
        "params"
    ]
    assert set(ndpc) - set(pcn) == {"local"}
    lc = TINY.local_mlp[-1]
    assert ndpc["fold"]["first"]["kernel"].shape[0] == pcn["fold"]["first"]["kernel"].shape[0] + lc


def test_with_decoder_sets_attention_for_pcn_only():
    assert with_decoder(TINY, "pcn").attention is False
    assert with_decoder(TINY, "pcn").decoder == "pcn"
    assert with_decoder(TINY, "fc").attention is True
    assert with_decoder(dataclasses.replace(TINY, attention=False), "ndpc").attention is False
    assert with_decoder(TINY, "pcn", attention=True).attention is True
    with pytest.raises(ValueError, match="decoder must be one of"):
        with_decoder(TINY, "pointr")


@pytest.mark.parametrize("n, levels", [(16384, 6), (128, 6), (96, 4), (131, 3), (1, 2)])
def test_tree_degrees_multiply_to_n(n, levels):
    degrees = tree_degrees(n, levels)
    assert len(degrees) == levels and int(np.prod(degrees)) == n
    assert list(degrees) == sorted(degrees, reverse=True)
    assert tree_degrees(16384, 6) == (8, 8, 4, 4, 4, 4)


def test_grid_shape_and_strided_coarse():
    assert grid_shape(16384) == (128, 128)
    assert grid_shape(128) == (8, 16)
    assert grid_shape(7) == (1, 7)
    dense = jnp.arange(2 * 12 * 3).reshape(2, 12, 3)
    np.testing.assert_array_equal(strided_coarse(dense, 4), dense[:, [0, 3, 6, 9]])
