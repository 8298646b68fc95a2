"""The certified EMD solver (auction + column generation) against scipy's exact assignment."""

import json
import pathlib

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from dpcgjax.losses import emd
from dpcgjax.losses.emd import certified as C
from dpcgjax.losses.emd.options import options_for
from tests.helpers import surface_pair


def exact(x, y):
    cost = cdist(x.astype(np.float64), y.astype(np.float64))
    r, c = linear_sum_assignment(cost)
    return cost[r, c].mean()


def test_auction_assignment_is_a_permutation_and_the_bracket_holds():
    x, y = surface_pair("torus", 128, "far", seed=0)
    x, y = x - x.mean(0), y - x.mean(0)
    out = C.certified_pair(x, y, options_for("eval"))
    assert sorted(out.perm.tolist()) == list(range(128))
    ref = exact(x, y)
    upper = np.linalg.norm(x.astype(np.float64) - y[out.perm], axis=1).mean()
    np.testing.assert_allclose(out.upper, upper, rtol=1e-12)
    assert out.lower <= ref * (1 + 1e-6) and out.upper >= ref * (1 - 1e-9)


def test_complete_permutation_fills_unassigned_rows_exactly():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    perm = C.complete_permutation(x, y, np.array([2, -1, 0, -1, -1, 5]))
    assert sorted(perm.tolist()) == list(range(6)) and perm[0] == 2 and perm[5] == 5


def test_certified_method_brackets_exact_within_1pct():
    x, y = surface_pair("box", 512, "far", seed=1)
    value, lower, upper = (
        float(v[0]) for v in emd(x[None], y[None], method="certified", return_bounds=True)
    )
    ref = exact(x, y)
    assert lower <= ref * (1 + 1e-6) <= upper * (1 + 1e-6)
    assert (upper - lower) / upper <= 0.01, (lower, upper, ref)


@pytest.mark.heavy
def test_16384_points_against_lsa():
    # One bench pair at the paper's size against scipy's LSA (heavy: LSA of 16384 x 16384).
    x, y = surface_pair("sphere", 16384, "near", seed=0)
    cache = pathlib.Path("results/bench_losses_exact16384.json")
    ref = json.loads(cache.read_text())["exact"][0] if cache.exists() else exact(x, y)
    value, lower, upper = (float(v[0]) for v in emd(x[None], y[None], return_bounds=True))
    assert lower <= ref * (1 + 1e-6) <= upper * (1 + 1e-6)
    assert (upper - lower) / upper <= 0.01, (lower, upper, ref)
