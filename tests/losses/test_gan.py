import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.losses.gan import discriminator_accuracy, discriminator_loss, generator_loss

REAL = np.array([[2.0, -1.0, 0.5], [0.0, 3.0, -0.25]])
FAKE = np.array([[-2.0, 1.5, 0.0], [-4.0, 0.3, 1.0]])


def _sig(z):
    return 1.0 / (1.0 + np.exp(-z))


def test_discriminator_loss_hand_value():
    want = 0.5 * np.mean(-np.log(_sig(REAL))) + 0.5 * np.mean(-np.log(1.0 - _sig(FAKE)))
    np.testing.assert_allclose(discriminator_loss(REAL, FAKE), want, rtol=1e-6)


@pytest.mark.parametrize("kind", ["l1", "l2", "none"])
def test_generator_loss_hand_value(kind):
    y = np.array([[1.0, -2.0, 0.5, 0.0], [0.25, 1.0, -1.0, 2.0]])
    gx = np.array([[0.5, -1.0, 0.5, 1.0], [0.0, 0.0, 0.0, 0.0]])
    adv = np.mean(-np.log(_sig(FAKE)))
    feat = {"l1": np.mean(np.abs(y - gx)), "l2": np.mean((y - gx) ** 2), "none": 0.0}[kind]
    total, parts = generator_loss(FAKE, y, gx, feature_loss=kind, adv_weight=0.1, feat_weight=20.0)
    np.testing.assert_allclose(parts["adv"], adv, rtol=1e-6)
    np.testing.assert_allclose(parts["feat"], feat, rtol=1e-6)
    np.testing.assert_allclose(total, 0.1 * adv + 20.0 * feat, rtol=1e-6)


def test_stable_at_extreme_logits():
    big = jnp.array([[100.0, -100.0]])
    # log(1 - sigmoid(100)) rounds to log(0) in float32; the logit form gives 100 for that
    # chunk and 0 for the other: each BCE averages to 50.
    np.testing.assert_allclose(discriminator_loss(-big, big), 0.5 * 50.0 + 0.5 * 50.0, rtol=1e-4)
    np.testing.assert_allclose(
        discriminator_loss(jnp.full((1, 2), 100.0), jnp.full((1, 2), -100.0)), 0.0, atol=1e-6
    )
    g = jax.grad(lambda r, f: discriminator_loss(r, f), argnums=(0, 1))(-big, big)
    assert all(np.isfinite(np.asarray(a)).all() for a in g)
    total, _ = generator_loss(jnp.full((1, 2), -100.0), jnp.zeros((1, 4)), jnp.zeros((1, 4)))
    np.testing.assert_allclose(total, 0.1 * 100.0, rtol=1e-4)
    assert np.isfinite(
        np.asarray(
            jax.grad(lambda f: generator_loss(f, jnp.zeros((1, 4)), jnp.ones((1, 4)))[0])(big)
        )
    ).all()


def test_discriminator_accuracy_averages_chunk_probabilities():
    real = np.array([[3.0, -1.0], [-3.0, 1.0], [0.2, 0.1]])  # mean sigmoid: >.5, <.5, >.5
    fake = np.array([[-3.0, 1.0], [3.0, 3.0], [-0.1, -0.1]])  # <.5, >.5, <.5
    acc_real, acc_fake = discriminator_accuracy(real, fake)
    np.testing.assert_allclose([acc_real, acc_fake], [2 / 3, 2 / 3])
    acc_real, acc_fake = discriminator_accuracy(np.array([1.0, -1.0]), np.array([-1.0, -1.0]))
    np.testing.assert_allclose([acc_real, acc_fake], [0.5, 1.0])


def test_bad_feature_loss_and_shapes_raise():
    with pytest.raises(ValueError, match="feature_loss must be one of"):
        generator_loss(FAKE, np.zeros((2, 4)), np.zeros((2, 4)), feature_loss="l3")
    with pytest.raises(ValueError, match="same shape"):
        generator_loss(FAKE, np.zeros((2, 4)), np.zeros((2, 5)))
