import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.config import preset
from dpcgjax.models.autoencoder import AutoEncoder, count_params, init_autoencoder
from dpcgjax.models.baselines import with_decoder

TINY = preset("tiny")[0].model

# Paper preset N-DPC parameter count, by hand from the layer sizes (Dense in->out: in*out + out).
# Encoder:
#   mlp1       3->128: 512              128->256: 33_024
#   attention  q 512->64: 32_832       k 512->64: 32_832     v 512->512: 262_656    gamma: 1
#   mlp2       512->512: 262_656        512->1024: 525_312
#   total 1_149_825
# Decoder:
#   coarse     1024->1024: 1_049_600    1024->1024: 1_049_600    1024->3072: 3_148_800
#   local      3->64: 256               64->128: 8_320           128->256: 33_024
#   fold       (2 + 256 + 3 + 1024 = 1285)->512: 658_432   512->512: 262_656   512->3: 1_539
#   total 6_212_227
PAPER_NDPC_PARAMS = 7_362_052


def test_paper_param_count_matches_hand_count():
    paper = preset("paper")[0].model
    shapes = jax.eval_shape(AutoEncoder(paper).init, jax.random.key(0), jnp.zeros((1, 2048, 3)))[
        "params"
    ]
    assert count_params(shapes["encoder"]) == 1_149_825
    assert count_params(shapes["decoder"]) == 6_212_227
    assert count_params(shapes) == PAPER_NDPC_PARAMS


def test_paper_shapes_by_eval_shape():
    paper = preset("paper")[0].model
    out = jax.eval_shape(
        lambda x: AutoEncoder(paper).init_with_output(jax.random.key(0), x)[0],
        jnp.zeros((2, 2048, 3)),
    )
    assert out["gfv"].shape == (2, 1024)
    assert out["coarse"].shape == (2, 1024, 3)
    assert out["dense"].shape == (2, 16384, 3)


@pytest.mark.parametrize("name", ["ndpc", "pcn"])
def test_encode_decode_methods_compose_to_call(name):
    cfg = with_decoder(TINY, name)
    params = init_autoencoder(cfg, jax.random.key(0), 64)
    model = AutoEncoder(cfg)
    pts = jax.random.normal(jax.random.key(1), (2, 50, 3))  # another N than at init
    mask = jnp.arange(50)[None] < jnp.array([[50], [31]])
    out = jax.jit(model.apply)({"params": params}, pts, mask)
    encode = jax.jit(lambda p, x, m: model.apply({"params": p}, x, m, method=AutoEncoder.encode))
    decode = jax.jit(lambda p, g: model.apply({"params": p}, g, method=AutoEncoder.decode))
    gfv = encode(params, pts, mask)
    coarse, dense = decode(params, gfv)
    np.testing.assert_allclose(out["gfv"], gfv, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["dense"], dense, rtol=1e-5, atol=1e-6)
    assert coarse.shape == (2, cfg.n_coarse, 3) and dense.shape == (2, cfg.n_dense, 3)
    assert ("attention" in params["encoder"]) == (name == "ndpc")


def test_init_autoencoder_rejects_no_points():
    with pytest.raises(ValueError, match="n_input"):
        init_autoencoder(TINY, jax.random.key(0), 0)
