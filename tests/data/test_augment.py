"""Training augmentation: same map on both clouds, inside the box, seeded, off by default."""

import dataclasses

import numpy as np

from dpcgjax.config import AugmentConfig
from dpcgjax.data.augment import augment_batch, augment_view, view_transform


def _pair(rng, n=256, g=1024):
    complete = rng.uniform(-0.45, 0.45, size=(g, 3)).astype(np.float32)
    return complete[:n].copy(), complete


def test_rotation_keeps_up_axis_and_horizontal_radius():
    cfg = AugmentConfig(enabled=True, scale=(1.0, 1.0), mirror=False, rotate_deg=40.0)
    rng = np.random.default_rng(0)
    m = view_transform(cfg, rng)
    pts = rng.normal(size=(50, 3))
    out = pts @ m.T
    np.testing.assert_allclose(out[:, 1], pts[:, 1], atol=1e-12)
    np.testing.assert_allclose(
        np.hypot(out[:, 0], out[:, 2]), np.hypot(pts[:, 0], pts[:, 2]), rtol=1e-12
    )
    assert not np.allclose(out, pts)


def test_partial_and_complete_get_the_same_map():
    """With no jitter and every partial point kept, each augmented partial point is the image of
    an input partial point under the map that took the complete cloud."""
    cfg = AugmentConfig(enabled=True, keep=(1.0, 1.0), jitter=0.0)
    rng = np.random.default_rng(3)
    partial, complete = _pair(rng)
    p2, c2 = augment_view(partial, complete, cfg, np.random.default_rng(7))
    # recover the linear map from the complete clouds by least squares, then apply it
    m, *_ = np.linalg.lstsq(complete.astype(np.float64), c2.astype(np.float64), rcond=None)
    mapped = partial @ m
    d = np.linalg.norm(p2[:, None] - mapped[None], axis=-1)
    assert d.min(axis=1).max() < 1e-5  # every output point is an image of an input point
    assert d.min(axis=0).max() < 1e-5  # and every input point has its image (a permutation)


def test_stays_in_the_unit_box_and_is_seeded():
    cfg = AugmentConfig(enabled=True, scale=(1.3, 1.4))
    rng = np.random.default_rng(1)
    partial, complete = _pair(rng)
    a = augment_view(partial, complete, cfg, np.random.default_rng(5))
    b = augment_view(partial, complete, cfg, np.random.default_rng(5))
    c = augment_view(partial, complete, cfg, np.random.default_rng(6))
    assert np.abs(a[1]).max() <= 0.5 + 1e-6
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
    assert a[0].shape == partial.shape and a[1].shape == complete.shape


def test_sparser_partial_keeps_a_fraction():
    cfg = AugmentConfig(
        enabled=True, keep=(0.3, 0.3), jitter=0.0, scale=(1.0, 1.0), rotate_deg=0.0, mirror=False
    )
    rng = np.random.default_rng(2)
    partial, complete = _pair(rng)
    p2, _ = augment_view(partial, complete, cfg, np.random.default_rng(0))
    assert len(np.unique(p2, axis=0)) == round(0.3 * len(partial))


def test_disabled_is_the_identity():
    rng = np.random.default_rng(4)
    partial, complete = _pair(rng)
    batch = {"partial": partial[None], "complete": complete[None]}
    assert augment_batch(batch, AugmentConfig(), rng) is batch
    on = augment_batch(batch, dataclasses.replace(AugmentConfig(), enabled=True), rng)
    assert on["partial"].shape == (1, 256, 3) and not np.array_equal(
        on["complete"], batch["complete"]
    )
