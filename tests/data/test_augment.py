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


def test_masked_view_is_the_complete_cloud_without_a_ball():
    """With mask_prob 1 the partial is made of the transformed complete cloud's points, the
    ratio's share of them is gone, and what is gone lies nearer one centre than what stays."""
    cfg = AugmentConfig(enabled=True, jitter=0.0, mask_prob=1.0, mask_ratio=(0.8, 0.8))
    partial, complete = _pair(np.random.default_rng(4), n=256, g=1000)
    p2, c2 = augment_view(partial, complete, cfg, np.random.default_rng(9))
    assert p2.shape == partial.shape and c2.shape == complete.shape
    d = np.linalg.norm(p2[:, None] - c2[None], axis=-1)
    assert d.min(axis=1).max() < 1e-6  # every partial point is a complete point
    kept = np.unique(d.argmin(axis=1))
    assert len(kept) <= 200  # 80 % of 1000 removed
    # some point is the centre: every point drawn lies beyond its 800 nearest
    dc = np.linalg.norm(c2[:, None] - c2[None], axis=-1)
    assert any(dc[c, kept].min() >= np.sort(dc[c])[799] for c in range(len(c2)))


def test_mask_prob_zero_draws_what_it_drew_before():
    """Masking off consumes no extra draws: the next draw of the rng is the same as without the
    field set, so a run without masking resumes on the same augmentations."""
    partial, complete = _pair(np.random.default_rng(5))
    outs = []
    for cfg in (AugmentConfig(enabled=True), AugmentConfig(enabled=True, mask_prob=0.0)):
        rng = np.random.default_rng(11)
        outs.append((*augment_view(partial, complete, cfg, rng), rng.random()))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    assert outs[0][2] == outs[1][2]


def test_mask_prob_mixes_both_kinds_of_partial():
    cfg = AugmentConfig(enabled=True, jitter=0.0, keep=(1.0, 1.0), mask_prob=0.5)
    partial, complete = _pair(np.random.default_rng(6), n=128, g=512)
    rng = np.random.default_rng(2)
    masked = []
    for _ in range(40):
        p2, c2 = augment_view(partial, complete, cfg, rng)
        d = np.linalg.norm(p2[:, None] - c2[None], axis=-1).min(axis=1)
        # the unmasked partial is complete[:128]: its images are complete points 0..127 only
        idx = np.linalg.norm(p2[:, None] - c2[None], axis=-1).argmin(axis=1)
        assert d.max() < 1e-5
        masked.append(bool(idx.max() >= 128))
    assert 8 < sum(masked) < 32


def test_bad_mask_settings_are_refused():
    import pytest

    with pytest.raises(ValueError, match="mask_prob"):
        AugmentConfig(mask_prob=1.5)
    with pytest.raises(ValueError, match="mask_ratio"):
        AugmentConfig(mask_ratio=(0.6, 1.0))
