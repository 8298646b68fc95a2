"""`dpcgjax.completion.keep_observed`: the scan's own points merged into a completion."""

import numpy as np
import pytest

from dpcgjax.completion import keep_observed


def _rows(a):
    return {tuple(r) for r in np.asarray(a).tolist()}


def test_every_scan_point_is_kept_and_the_size_stays():
    rng = np.random.default_rng(0)
    dense = rng.normal(size=(1000, 3)).astype(np.float32)
    scan = rng.uniform(5, 6, (120, 3)).astype(np.float32)  # apart from dense: rows tell apart
    scan = np.concatenate([scan, scan[:20]])  # duplicates count once
    out = keep_observed(dense, scan, np.random.default_rng(1))
    assert out.shape == dense.shape and out.dtype == dense.dtype
    assert _rows(out[:120]) == _rows(scan)
    # the rest are 880 distinct completion points in their original order
    rest = out[120:]
    pos = [int(np.flatnonzero((dense == r).all(1))[0]) for r in rest]
    assert len(set(pos)) == 880 and pos == sorted(pos)


def test_each_scan_point_replaces_its_nearest_completion_point():
    rng = np.random.default_rng(0)
    dense = rng.uniform(-1, 1, (2000, 3))
    hit = rng.choice(2000, 300, replace=False)
    scan = dense[hit] + rng.normal(scale=1e-4, size=(300, 3))  # each beside one dense point
    out = keep_observed(dense, scan, np.random.default_rng(1))
    np.testing.assert_array_equal(out[300:], np.delete(dense, hit, axis=0))
    # two scan points on one completion point: the second takes its next nearest
    pair = np.stack([dense[0], dense[0] + 1e-5])
    out = keep_observed(dense, pair, np.random.default_rng(0))
    gone = _rows(dense) - _rows(out[2:])
    d = np.linalg.norm(dense - dense[0], axis=1)
    assert gone == _rows(dense[np.argsort(d)[:2]])


def test_a_dense_scan_fills_at_most_the_share():
    rng = np.random.default_rng(0)
    dense = rng.normal(size=(400, 3))
    scan = rng.uniform(5, 6, (5000, 3))
    out = keep_observed(dense, scan, np.random.default_rng(1), max_share=0.25)
    assert out.shape == (400, 3)
    from_scan = (out[:, 0] >= 5).sum()
    assert from_scan == 100 and _rows(out[:100]) <= _rows(scan)
    np.testing.assert_array_equal(keep_observed(dense, scan, np.random.default_rng(1), 0.0), dense)


@pytest.mark.parametrize(
    "dense, scan, share, message",
    [
        (np.zeros((10, 2)), np.zeros((3, 3)), 0.5, "expects"),
        (np.zeros((10, 3)), np.zeros(3), 0.5, "expects"),
        (np.zeros((10, 3)), np.zeros((3, 3)), 1.5, "max_share"),
    ],
)
def test_bad_arguments_are_named(dense, scan, share, message):
    with pytest.raises(ValueError, match=message):
        keep_observed(dense, scan, np.random.default_rng(0), share)
