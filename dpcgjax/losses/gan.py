"""The GAN losses of DPCG-Net (paper III-C, eqs. 2-6), from the discriminator's logits.

The discriminator gives one logit per d-sized chunk ([B, D // d], see models/discriminator.py).
The paper averages the chunk outputs; here BCE is taken per chunk and then averaged over
chunks and batch (PatchGAN's averaging), which is the numerically stable form on logits:
log sigmoid never rounds to log 0, so logits of +-100 give finite losses and gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from dpcgjax.config import FEATURE_LOSSES


def bce_with_logits(logits: jnp.ndarray, target: float) -> jnp.ndarray:
    """Eq. (3), L_bce(sigmoid(z), t) = -(t log s + (1 - t) log(1 - s)), from logits z, averaged.

    Args:
      logits: [...] discriminator logits.
      target: the label t, 0 or 1.
    Returns:
      scalar mean over all entries.
    """
    logits = jnp.asarray(logits)
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, jnp.full_like(logits, target)))


def discriminator_loss(real_logits: jnp.ndarray, fake_logits: jnp.ndarray) -> jnp.ndarray:
    """Eq. (2): Loss_D = 0.5 L_bce(D(x, y), 1) + 0.5 L_bce(D(x, G(x)), 0).

    Args:
      real_logits: D(x, y), [B, D // d] (or any shape).
      fake_logits: D(x, G(x)), same kind of shape.
    Returns:
      scalar, each BCE the mean over chunks and batch.
    """
    return 0.5 * bce_with_logits(real_logits, 1.0) + 0.5 * bce_with_logits(fake_logits, 0.0)


def feature_distance(y: jnp.ndarray, gx: jnp.ndarray, kind: str) -> jnp.ndarray:
    """Eq. (5) and its Table V variants between GFVs y and G(x), [B, D] each.

    "l1": mean |y - G(x)| over features and batch (the paper's ||y - G(x)||_1 divided by B D:
    with the mean, beta = 20 brings it to the size of the BCE term); "l2": mean (y - G(x))^2;
    "none": 0.
    """
    if kind not in FEATURE_LOSSES:
        raise ValueError(f"feature_loss must be one of {FEATURE_LOSSES}, got {kind!r}")
    y, gx = jnp.asarray(y), jnp.asarray(gx)
    if y.shape != gx.shape:
        raise ValueError(f"y and G(x) must have the same shape, got {y.shape} and {gx.shape}")
    if kind == "l1":
        return jnp.mean(jnp.abs(y - gx))
    if kind == "l2":
        return jnp.mean(jnp.square(y - gx))
    return jnp.zeros((), jnp.result_type(y.dtype, jnp.float32))


def generator_adversarial_loss(fake_logits: jnp.ndarray) -> jnp.ndarray:
    """Eq. (4): Loss_adv^G = L_bce(D(x, G(x)), 1), the generator's side of the game.

    Args:
      fake_logits: D(x, G(x)), [B, D // d].
    Returns:
      scalar.
    """
    return bce_with_logits(fake_logits, 1.0)


def generator_loss(
    fake_logits: jnp.ndarray,
    y: jnp.ndarray,
    gx: jnp.ndarray,
    *,
    feature_loss: str = "l1",
    adv_weight: float = 0.1,
    feat_weight: float = 20.0,
) -> tuple[jnp.ndarray, dict]:
    """Eq. (6): Loss_G = alpha Loss_adv^G + beta Loss_L1, with
    Loss_adv^G = L_bce(D(x, G(x)), 1) (eq. 4).

    Args:
      fake_logits: D(x, G(x)), [B, D // d].
      y: GFV of the ground truth, [B, D].
      gx: G(x), [B, D].
      feature_loss: "l1" (eq. 5), "l2" or "none" (Table V).
      adv_weight: alpha (0.1 in the paper).
      feat_weight: beta (20 in the paper).
    Returns:
      (total scalar, dict(adv=Loss_adv^G, feat=the unweighted feature term)).
    """
    adv = generator_adversarial_loss(fake_logits)
    feat = feature_distance(y, gx, feature_loss)
    return adv_weight * adv + feat_weight * feat, {"adv": adv, "feat": feat}


def discriminator_accuracy(
    real_logits: jnp.ndarray, fake_logits: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Fractions of real pairs judged real and of fake pairs judged fake.

    A sample's verdict is the paper's: the mean over its chunks of sigmoid(logit), real when
    above 0.5.

    Args:
      real_logits: D(x, y), [B, n_chunks] (or [B] for one chunk).
      fake_logits: D(x, G(x)), same kind of shape.
    Returns:
      (acc_real, acc_fake), scalars in [0, 1].
    """

    def prob(logits):
        logits = jnp.asarray(logits)
        return jax.nn.sigmoid(logits.reshape(logits.shape[0], -1)).mean(axis=-1)

    return jnp.mean(prob(real_logits) > 0.5), jnp.mean(prob(fake_logits) < 0.5)
