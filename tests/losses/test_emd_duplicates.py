"""The certified EMD on clouds that repeat points: exact through the merged points, checked
against scipy's assignment on the expanded clouds and its LP on the weighted problem; a
bracket that stays wider than the gap is a warning, never silent."""

import time

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.sparse import coo_matrix
from scipy.spatial.distance import cdist

from dpcgjax.losses import emd
from dpcgjax.losses.emd import certified as C
from dpcgjax.losses.emd import merged as M
from dpcgjax.losses.emd.options import options_for
from tests.helpers import lsa_emd
from tests.losses.test_emd_certified import check_certificate, completion_pair


def repeated(rng, distinct: int, copies: int) -> np.ndarray:
    """`distinct` random points, each `copies` times, shuffled -> [distinct * copies, 3]."""
    pts = np.repeat(rng.random((distinct, 3)), copies, axis=0)
    return pts[rng.permutation(len(pts))].astype(np.float32)


def weighted_lp(xu, a, yv, b) -> float:
    """Independent reference: the transportation LP between weighted points (scipy HiGHS),
    as a mean cost per unit of mass."""
    u, v = len(a), len(b)
    cost = cdist(np.float64(xu), np.float64(yv)).ravel()
    e = np.arange(u * v)
    rows = np.concatenate([e // v, u + e % v])
    lhs = coo_matrix((np.ones(2 * u * v), (rows, np.concatenate([e, e]))), shape=(u + v, u * v))
    res = linprog(cost, A_eq=lhs.tocsr(), b_eq=np.r_[a, b].astype(float), method="highs")
    assert res.status == 0
    return res.fun / a.sum()


@pytest.mark.parametrize("shape", [(40, 50, 25, 80), (16, 125, 2000, 1)])
def test_repeated_points_are_exact_against_lsa_of_the_expanded_clouds(shape):
    # Both clouds repeat points, or one: 16 points x 125 against 2000 distinct ones.
    rng = np.random.default_rng(0)
    x, y = repeated(rng, *shape[:2]), repeated(rng, *shape[2:])
    ref = lsa_emd(x, y)
    out = emd(x[None], y[None], method="certified", return_bounds=True)
    value, lower, upper = (float(v[0]) for v in out)
    assert lower <= ref * (1 + 1e-6) and upper >= ref * (1 - 1e-6)
    assert value == pytest.approx(ref, rel=1e-6), (value, ref)
    c = np.concatenate([x, y]).mean(0)
    check_certificate(x - c, y - c, C.certified_pair(x - c, y - c, options_for("certified")), ref)


def test_expand_turns_an_integral_plan_into_its_permutation():
    inv_x, inv_y = np.array([1, 0, 1, 2, 0, 1]), np.array([0, 0, 1, 1, 1, 0])
    mass = np.array([[1, 1], [2, 1], [0, 1]])  # rows: x's distinct points, columns: y's
    perm = M.expand(mass, inv_x, inv_y)
    assert np.array_equal(np.sort(perm), np.arange(6))
    got = np.zeros_like(mass)
    np.add.at(got, (inv_x, inv_y[perm]), 1)
    assert np.array_equal(got, mass)


def test_distinct_clouds_keep_the_auction():
    x, y = completion_pair("good", 1024)
    mx, my = M.merge(x), M.merge(y)
    assert not M.worth_merging(mx, my, 1024)
    assert M.worth_merging(M.merge(np.repeat(x[:512], 2, 0)), my, 1024)


def test_a_bracket_wider_than_the_gap_is_a_warning():
    x, y = completion_pair("wrong", 1024)
    with pytest.warns(RuntimeWarning, match="wider than gap=1e-06 after 2 rounds"):
        out = emd(x[None], y[None], method="certified", gap=1e-6, rounds=2, return_bounds=True)
    assert float(out[1][0]) <= float(out[2][0])


@pytest.mark.slow
def test_the_16384_point_duplicate_pairs_are_exact_and_fast():
    # 256 points x 64 against 256 x 64 (the auction read 0.1610 in [0.0986, 0.1610] after
    # 197 s), and 16 points x 1024 against 16384 distinct ones (no answer in 400 s).
    r = np.random.default_rng(1)
    a = np.repeat(r.random((256, 3)), 64, 0)
    b = np.repeat(r.random((256, 3)), 64, 0)
    ref = weighted_lp(a[::64], np.full(256, 64), b[::64], np.full(256, 64))
    t0 = time.perf_counter()
    value, lower, upper = (float(v[0]) for v in emd(a[None], b[None], return_bounds=True))
    assert time.perf_counter() - t0 < 30
    assert value == pytest.approx(ref, rel=1e-6) and lower <= ref * (1 + 1e-6) <= upper * (1 + 2e-6)
    x = np.repeat(r.random((16, 3)), 1024, 0).astype(np.float32)
    y = r.random((16384, 3)).astype(np.float32)
    c = np.concatenate([x, y]).mean(0)
    t0 = time.perf_counter()
    out = C.certified_pair(x - c, y - c, options_for("certified"))
    assert time.perf_counter() - t0 < 30
    check_certificate(x - c, y - c, out)  # a permutation above, a float64 dual over all pairs
    assert out.upper - out.lower <= 1e-6 * out.upper
