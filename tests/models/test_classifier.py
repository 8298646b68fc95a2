import jax
import jax.numpy as jnp
import numpy as np

from dpcgjax.models.classifier import PointNetClassifier


def test_shapes_dropout_and_mask():
    clf = PointNetClassifier(n_classes=8)
    pts = jax.random.normal(jax.random.key(0), (2, 40, 3))
    params = jax.jit(clf.init)(jax.random.key(1), pts)["params"]
    assert params["points"]["dense_3"]["kernel"].shape == (256, 1024)
    assert [params[f"head_{i}"]["kernel"].shape for i in range(2)] == [(1024, 512), (512, 256)]
    assert params["logits"]["kernel"].shape == (256, 8)
    apply = jax.jit(clf.apply, static_argnames="train")
    eval_logits = apply({"params": params}, pts)
    assert eval_logits.shape == (2, 8)
    np.testing.assert_array_equal(eval_logits, apply({"params": params}, pts))
    train_logits = apply({"params": params}, pts, train=True, rngs={"dropout": jax.random.key(2)})
    assert np.abs(np.asarray(train_logits - eval_logits)).max() > 1e-6
    # Padding with a mask changes nothing.
    padded = jnp.concatenate([pts, 100.0 + pts[:, :7]], axis=1)
    mask = jnp.arange(47)[None].repeat(2, 0) < 40
    np.testing.assert_allclose(
        apply({"params": params}, padded, mask), eval_logits, rtol=1e-5, atol=1e-5
    )
