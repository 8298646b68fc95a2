"""Metrics: F-Score against a direct numpy count, reporting scales, per-category averaging."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from dpcgjax import metrics


def nearest(p, q):
    """Euclidean distance of each point of p: [N, 3] to its nearest point of q: [M, 3]."""
    return cKDTree(q).query(p)[0]


def ref_fscore(pred, gt, th):
    p = (nearest(pred, gt) < th).mean()
    r = (nearest(gt, pred) < th).mean()
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def pair(seed, n=200, m=150, noise=0.01):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(-0.5, 0.5, size=(2, m, 3)).astype(np.float32)
    pred = gt[:, rng.integers(0, m, n)] + rng.normal(size=(2, n, 3)) * noise
    pred[1, : n // 3] += 0.3  # outliers: precision and recall differ for the second pair
    return pred.astype(np.float32), gt


@pytest.mark.parametrize("backend", ["kdtree", "brute"])
def test_fscore_matches_direct_count(backend):
    pred, gt = pair(0)
    for th in (0.01, 0.02):
        want = [ref_fscore(a, b, th) for a, b in zip(pred, gt)]
        got = np.asarray(metrics.fscore(pred, gt, th, backend=backend))
        np.testing.assert_allclose(got, want, rtol=1e-5)
        assert 0 < got.min() and got.max() < 1


def test_fscore_is_one_for_identical_and_zero_for_far_clouds():
    _, gt = pair(1)
    np.testing.assert_allclose(metrics.fscore(gt, gt), 1.0)
    np.testing.assert_allclose(metrics.fscore(gt + 5.0, gt), 0.0)


def test_fscore_with_masks_ignores_padding():
    pred, gt = pair(2)
    pm = np.ones(pred.shape[:2], bool)
    pm[:, -40:] = False
    want = [ref_fscore(a[:-40], b, 0.01) for a, b in zip(pred, gt)]
    np.testing.assert_allclose(metrics.fscore(pred, gt, x_mask=pm), want, rtol=1e-5)


@pytest.mark.parametrize("threshold", [0.0, -0.01, float("nan"), float("inf")])
def test_fscore_rejects_bad_threshold(threshold):
    pred, gt = pair(3)
    with pytest.raises(ValueError, match="threshold"):
        metrics.fscore(pred, gt, threshold)


def test_reporting_scales_match_reference_definitions():
    pred, gt = pair(4)
    d1 = [nearest(a, b) for a, b in zip(pred, gt)]
    d2 = [nearest(b, a) for a, b in zip(pred, gt)]
    sq = np.array([(u**2).mean() + (v**2).mean() for u, v in zip(d1, d2)])
    lin = np.array([u.mean() + v.mean() for u, v in zip(d1, d2)])
    np.testing.assert_allclose(metrics.cd_paper_x1e3(pred, gt), 1e3 * lin, rtol=1e-5)
    np.testing.assert_allclose(metrics.cd_l1_x1e3(pred, gt), 1e3 * lin / 2, rtol=1e-5)
    np.testing.assert_allclose(metrics.cd_l2_x1e3(pred, gt), 1e3 * sq, rtol=1e-5)
    np.testing.assert_allclose(metrics.cd_l2_x1e4(pred, gt), 1e4 * sq, rtol=1e-5)
    for name in metrics.REPORT_SCALES:  # the table and the functions name the same things
        assert getattr(metrics, name).__name__ == name


def test_emd_x10_is_ten_times_exact_emd():
    """At 64 points the metric is the exact assignment, so it matches scipy's to float32."""
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(2, 2, 64, 3)).astype(np.float32)
    want = []
    for x, y in zip(a, b):
        cost = cdist(x.astype(np.float64), y.astype(np.float64))
        rows, cols = linear_sum_assignment(cost)
        want.append(10 * cost[rows, cols].mean())
    np.testing.assert_allclose(metrics.emd_x10(a, b), want, rtol=1e-6)


def test_per_category_mean_averages_categories_first():
    values = [1.0, 3.0, 10.0, 0.0, 2.0]
    cats = ["chair", "chair", "lamp", "car", "car"]
    per_cat, mean = metrics.per_category_mean(values, cats)
    assert list(per_cat) == ["car", "chair", "lamp"]
    assert per_cat == {"car": 1.0, "chair": 2.0, "lamp": 10.0}
    assert mean == pytest.approx(13.0 / 3)
    assert mean != pytest.approx(np.mean(values))  # the sample mean would be 3.2


@pytest.mark.parametrize(
    "values,cats,match",
    [
        ([], [], "empty"),
        ([1.0, 2.0], ["a"], "same length"),
        ([[1.0], [2.0]], ["a", "b"], "flat"),
        ([1.0, float("nan")], ["a", "b"], "NaN"),
    ],
)
def test_per_category_mean_rejects_bad_input(values, cats, match):
    with pytest.raises(ValueError, match=match):
        metrics.per_category_mean(values, cats)
