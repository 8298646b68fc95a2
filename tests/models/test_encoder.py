import dataclasses

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.config import preset
from dpcgjax.models.encoder import Encoder

TINY = preset("tiny")[0].model


def _init_with_gamma(cfg, points, gamma):
    """Encoder params with the attention gamma set, so attention actually changes F."""
    params = jax.jit(Encoder(cfg).init)(jax.random.key(0), points)["params"]
    params = flax.core.unfreeze(params)
    params["attention"]["gamma"] = jnp.asarray(gamma, jnp.float32)
    return params


def _cloud(n, seed):
    return jax.random.normal(jax.random.key(seed), (n, 3))


def test_shapes_tiny_and_paper():
    pts = jnp.zeros((2, 40, 3))
    params = Encoder(TINY).init(jax.random.key(0), pts)["params"]
    assert Encoder(TINY).apply({"params": params}, pts).shape == (2, TINY.gfv_dim)
    paper = preset("paper")[0].model
    out = jax.eval_shape(
        lambda p: Encoder(paper).init_with_output(jax.random.key(0), p)[0], jnp.zeros((3, 2048, 3))
    )
    assert out.shape == (3, 1024)


def test_attention_params_follow_sagan():
    params = Encoder(TINY).init(jax.random.key(0), jnp.zeros((1, 8, 3)))["params"]
    c = 2 * TINY.enc_mlp1[-1]  # F = concat(f, g)
    att = params["attention"]
    assert att["query"]["kernel"].shape == (c, c // 8)
    assert att["key"]["kernel"].shape == (c, c // 8)
    assert att["value"]["kernel"].shape == (c, c)
    assert att["gamma"].shape == () and float(att["gamma"]) == 0.0
    no_att = dataclasses.replace(TINY, attention=False)
    assert (
        "attention" not in Encoder(no_att).init(jax.random.key(0), jnp.zeros((1, 8, 3)))["params"]
    )


def test_padded_masked_cloud_gives_unpadded_gfv():
    a, b = _cloud(30, 1), _cloud(19, 2)
    params = _init_with_gamma(TINY, a[None], 0.8)
    apply = jax.jit(Encoder(TINY).apply)
    ref_a = apply({"params": params}, a[None])
    ref_b = apply({"params": params}, b[None])
    # Pad b with far-away junk: if padding leaked into a max-pool or the attention it would show.
    junk = 50.0 + _cloud(11, 3)
    batch = jnp.stack([a, jnp.concatenate([b, junk])])
    mask = jnp.stack([jnp.ones(30, bool), jnp.arange(30) < 19])
    out = apply({"params": params}, batch, mask)
    np.testing.assert_allclose(out[0], ref_a[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[1], ref_b[0], rtol=1e-5, atol=1e-5)
    # Without the mask the junk changes the GFV (the check above can fail).
    unmasked = apply({"params": params}, batch)
    assert np.abs(np.asarray(unmasked[1] - ref_b[0])).max() > 1e-2


def test_attention_is_active_and_permutation_invariant():
    a = _cloud(25, 4)
    params = _init_with_gamma(TINY, a[None], 0.8)
    apply = jax.jit(Encoder(TINY).apply)
    out = apply({"params": params}, a[None])
    perm = jax.random.permutation(jax.random.key(5), 25)
    np.testing.assert_allclose(apply({"params": params}, a[perm][None]), out, rtol=1e-5, atol=1e-5)
    params0 = _init_with_gamma(TINY, a[None], 0.0)
    assert np.abs(np.asarray(apply({"params": params0}, a[None]) - out)).max() > 1e-3


def test_gfv_is_max_of_linear_features():
    # The last enc_mlp2 layer is linear, so the GFV can be negative (the generator is linear to
    # match).
    pts = jax.random.normal(jax.random.key(0), (4, 64, 3))
    params = Encoder(TINY).init(jax.random.key(1), pts)["params"]
    gfv = Encoder(TINY).apply({"params": params}, pts)
    assert float(gfv.min()) < 0.0


@pytest.mark.parametrize(
    "points, mask, match",
    [
        (np.zeros((10, 3)), None, r"\[B, N, 3\]"),
        (np.zeros((2, 10, 2)), None, r"\[B, N, 3\]"),
        (np.zeros((2, 10, 3)), np.ones((2, 9), bool), "mask must have shape"),
    ],
)
def test_bad_input_raises(points, mask, match):
    params = Encoder(TINY).init(jax.random.key(0), jnp.zeros((1, 8, 3)))["params"]
    with pytest.raises(ValueError, match=match):
        Encoder(TINY).apply({"params": params}, points, mask)


def _attention_reference(att, feats, mask=None):
    """The block as its formula reads, in float64 numpy: v = F W_v + b_v, A = softmax over the
    valid keys of q k^T / sqrt(C/8), F' = gamma A v + F."""
    f = np.asarray(feats, np.float64)
    dense = {
        k: (np.asarray(att[k]["kernel"], np.float64), np.asarray(att[k]["bias"]))
        for k in att
        if k != "gamma"
    }
    q, k, v = (f @ dense[n][0] + dense[n][1] for n in ("query", "key", "value"))
    logits = np.einsum("bnc,bmc->bnm", q, k) / np.sqrt(q.shape[-1])
    if mask is not None:
        logits = np.where(np.asarray(mask)[:, None, :], logits, -np.inf)
    a = np.exp(logits - logits.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    return float(att["gamma"]) * np.einsum("bnm,bmc->bnc", a, v) + f


@pytest.mark.parametrize("masked", [False, True])
def test_attention_over_a_shared_half_matches_the_formula_on_the_concatenation(masked):
    # The encoder passes f and g apart (A multiplies f's channels only); the block must equal
    # the SAGAN formula on F = concat(f, tile(g)), with the same parameters.
    from dpcgjax.models.encoder import SelfAttention

    rng = np.random.default_rng(0)
    f = jnp.asarray(rng.normal(size=(2, 20, 16)), jnp.float32)
    g = jnp.asarray(rng.normal(size=(2, 16)), jnp.float32)
    full = jnp.concatenate([f, jnp.broadcast_to(g[:, None], f.shape)], axis=-1)
    mask = jnp.asarray(np.arange(20) < np.array([[20], [13]])) if masked else None
    params = flax.core.unfreeze(SelfAttention().init(jax.random.key(1), full)["params"])
    params["gamma"] = jnp.float32(0.7)
    ref = _attention_reference(params, full, mask)
    for out in (
        SelfAttention().apply({"params": params}, f, mask, shared=g),
        SelfAttention().apply({"params": params}, full, mask),
    ):
        rows = slice(None) if mask is None else np.asarray(mask)
        np.testing.assert_allclose(np.asarray(out)[rows], ref[rows], rtol=1e-5, atol=1e-5)
    # Both forms create the same parameters from the same key (the shipped weights load).
    split = SelfAttention().init(jax.random.key(1), f, None, shared=g)["params"]
    for a, b in zip(
        jax.tree.leaves(split),
        jax.tree.leaves(SelfAttention().init(jax.random.key(1), full)["params"]),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
