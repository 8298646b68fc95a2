"""The certified EMD solver (auction + column generation) against scipy's exact assignment,
on completion-like pairs of five kinds (built from the synthetic meshes)."""

import json
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from dpcgjax.losses import emd
from dpcgjax.losses.emd import certified as C
from dpcgjax.losses.emd import repair as R
from dpcgjax.losses.emd.options import options_for
from dpcgjax.losses.emd.sparse import coarse_guide, unique_edges
from tests.helpers import lsa_emd, surface_pair

KINDS = ("good", "blob", "wrong", "partial", "surface")


def completion_pair(kind: str, n: int, seed: int = 0):
    """A pair like a completion against its truth y (a car mesh's surface sample):
    good: another sample with noise 0.01; blob: a Gaussian of the truth's mean and spread;
    wrong: a chair's sample; partial: the half with x above the median, resampled to n;
    surface: another sample of the same mesh. -> x, y [n, 3] float32."""
    from dpcgjax.data.synthetic import make_mesh, sample_complete

    rng = np.random.default_rng(seed)
    car = make_mesh("car", rng)
    y = sample_complete(car, n, rng).astype(np.float64)
    if kind == "blob":
        x = y.mean(0) + y.std(0) * rng.normal(size=y.shape)
    elif kind == "wrong":
        x = sample_complete(make_mesh("chair", rng), n, rng)
    elif kind == "partial":
        half = y[y[:, 0] > np.median(y[:, 0])]
        x = half[rng.integers(len(half), size=n)]
    else:
        x = sample_complete(car, n, rng)
        if kind == "good":
            x = x + 0.01 * rng.normal(size=x.shape)
    return np.asarray(x, np.float32), y.astype(np.float32)


def dual_lower_bound(x, y, price, rows=512):
    """The lower bound of the prices, recomputed in float64 over every pair (blocks of rows):
    mean_i min_j (C_ij + p_j) - mean_j p_j."""
    x, y, p = (np.asarray(a, np.float64) for a in (x, y, price))
    f = np.concatenate([(cdist(x[i : i + rows], y) + p).min(1) for i in range(0, len(x), rows)])
    return f.mean() - p.mean()


def check_certificate(x, y, out, ref=None):
    """The bracket is an actual permutation's cost and a feasible dual's value."""
    n = len(x)
    assert np.array_equal(np.sort(out.perm), np.arange(n))
    cost = np.linalg.norm(x.astype(np.float64) - y[out.perm].astype(np.float64), axis=1).mean()
    np.testing.assert_allclose(out.upper, cost, rtol=1e-12)
    assert out.lower <= dual_lower_bound(x, y, out.price) + 1e-5
    if ref is not None:
        # 1e-8: an exact bracket (repeated points, `merged`) meets ref up to the rounding of
        # the centring
        assert out.lower <= ref * (1 + 1e-6) and out.upper >= ref * (1 - 1e-8)


def test_auction_assignment_is_a_permutation_and_the_bracket_holds():
    x, y = surface_pair("torus", 128, "far", seed=0)
    x, y = x - x.mean(0), y - x.mean(0)
    out = C.certified_pair(x, y, options_for("certified"))
    check_certificate(x, y, out, lsa_emd(x, y))


def test_complete_permutation_fills_unassigned_rows_exactly():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    perm = C.complete_permutation(x, y, np.array([2, -1, 0, -1, -1, 5]))
    assert sorted(perm.tolist()) == list(range(6)) and perm[0] == 2 and perm[5] == 5


@pytest.mark.parametrize("kind,n", [(k, 1024) for k in KINDS] + [("blob", 2048)])
def test_certified_brackets_lsa_on_completion_pairs(kind, n):
    # The certificate holds on every kind, and the bracket meets the 1 % target.
    x, y = completion_pair(kind, n)
    c = np.concatenate([x, y]).mean(0)
    out = C.certified_pair(x - c, y - c, options_for("certified", gap=0.01))
    check_certificate(x - c, y - c, out, lsa_emd(x, y))
    assert (out.upper - out.lower) / out.upper <= 0.01, (kind, out.lower, out.upper)


def test_certified_with_the_guide_candidates_still_brackets_lsa():
    # candidates="guide" (the coarse Sinkhorn's destinations, the solver's first graph before
    # the matched candidates) is kept for comparison; it stays certified and within 1 %.
    x, y = completion_pair("wrong", 512)
    c = np.concatenate([x, y]).mean(0)
    out = C.certified_pair(x - c, y - c, options_for("certified", gap=0.01, candidates="guide"))
    check_certificate(x - c, y - c, out, lsa_emd(x, y))
    assert (out.upper - out.lower) / out.upper <= 0.01


def graph_optimum(x, y, rows, cols):
    """The cheapest perfect matching within the edges (rows, cols) and the rank matchings, as
    a mean cost: scipy's LSA with every other pair priced out."""
    n = len(x)
    r = np.concatenate([rows, np.tile(np.arange(n), 3)])
    c = np.concatenate([cols, *C.rank_matchings(x, y)])
    cost = np.full((n, n), 1e3)
    cost[r, c] = np.linalg.norm(x[r] - y[c], axis=1)
    i, j = linear_sum_assignment(cost)
    assert (cost[i, j] < 1e3).all()
    return cost[i, j].mean()


def test_matched_candidates_hold_a_near_optimal_matching_of_a_far_pair():
    # A chair against a car: mass travels far, past each point's nearest points. The best
    # matching within the matched candidates is within 1.5 % of the exact EMD (measured
    # 0.8 %), and nearer than within the coarse Sinkhorn's candidates (1.9 %), with the
    # subsample at 1/8 of the points as at 16384. (At 1024 points, 128 subsampled, the
    # guide's are the nearer: 1.3 % against 2.3 %; the matched ones gain with N.)
    x, y = (a.astype(np.float64) for a in completion_pair("wrong", 1536))
    c = np.concatenate([x, y]).mean(0)
    x, y, n, m = x - c, y - c, len(x), 192
    exact = lsa_emd(x, y)
    rows, cols = C.matched_candidates(x, y, m=m, k_near=16, k_sub=3, k_match=16)
    key = rows * n + cols
    assert np.array_equal(key, np.unique(key)) and rows.min() >= 0 and cols.max() < n
    near = np.argsort(cdist(x, y), axis=1)[:, :16]  # every row keeps its nearest points
    assert np.isin(np.repeat(np.arange(n), 16) * n + near.ravel(), key).all()
    matched = graph_optimum(x, y, rows, cols) / exact
    opts = options_for("certified", coarse=m)  # k_near 16, k_moved 32, k_cap 64
    sub = jnp.asarray(np.random.default_rng(0).permutation(n)[:m], jnp.int32)
    guide = coarse_guide(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), sub, opts)
    guided = graph_optimum(x, y, *C.guide_candidates(x, y, guide, opts)) / exact
    assert matched < 1.015 and matched < guided, (matched, guided)


def test_padded_width_steps_are_few_and_tight():
    widths = [C.padded_width(d) for d in range(1, 1025)]
    assert all(w >= d and w % 16 == 0 for d, w in zip(range(1, 1025), widths))
    assert widths == sorted(widths)
    assert len({w for w in widths if 64 <= w <= 512}) == 13
    assert max(w / d for d, w in zip(range(64, 1025), widths[63:])) <= 1.25
    assert max(w / d for d, w in zip(range(256, 1025), widths[255:])) <= 1.21


def test_unique_edges_is_numpys_unique():
    rng = np.random.default_rng(2)
    rows, cols = rng.integers(50, size=2000), rng.integers(50, size=2000)
    r, c = unique_edges(rows, cols, 50)
    want = np.unique(rows * 50 + cols)
    assert np.array_equal(r * 50 + c, want) and r.dtype == np.int64


def test_certified_method_brackets_exact_within_1pct():
    x, y = surface_pair("box", 512, "far", seed=1)
    value, lower, upper = (
        float(v[0]) for v in emd(x[None], y[None], method="certified", return_bounds=True)
    )
    ref = lsa_emd(x, y)
    assert lower <= ref * (1 + 1e-6) <= upper * (1 + 1e-6) and value == upper
    assert (upper - lower) / upper <= 0.01, (lower, upper, ref)


@pytest.mark.heavy
@pytest.mark.usefixtures("xla_optimized")  # minutes of solver loops: the compile pays for itself
def test_16384_points_against_lsa():
    # One bench pair at the paper's size against scipy's LSA (heavy: LSA of 16384 x 16384).
    x, y = surface_pair("sphere", 16384, "near", seed=0)
    cache = pathlib.Path("results/bench_losses_exact16384.json")
    ref = json.loads(cache.read_text())["exact"][0] if cache.exists() else lsa_emd(x, y)
    value, lower, upper = (
        float(v[0]) for v in emd(x[None], y[None], method="certified", return_bounds=True)
    )
    assert lower <= ref * (1 + 1e-6) <= upper * (1 + 1e-6)
    assert (upper - lower) / upper <= 0.01, (lower, upper, ref)


@pytest.mark.heavy
@pytest.mark.usefixtures("xla_optimized")
@pytest.mark.parametrize("kind", KINDS)
def test_16384_points_certificate_on_completion_pairs(kind):
    # At the paper's size LSA takes minutes per pair; the certificate is checked instead: a
    # permutation's cost above, a float64 dual over all N^2 pairs below, within 1 %.
    x, y = completion_pair(kind, 16384)
    c = np.concatenate([x, y]).mean(0)
    out = C.certified_pair(x - c, y - c, options_for("certified", gap=0.01))
    check_certificate(x - c, y - c, out)
    assert (out.upper - out.lower) / out.upper <= 0.01, (kind, out.lower, out.upper)


def test_best_columns_on_both_sides_is_the_double_c_transform_over_all_pairs():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(300, 3)), rng.normal(size=(300, 3)) + 0.3
    price = 0.1 * rng.normal(size=300)
    f, arg = C.best_columns(np.float32(x), np.float32(y), np.float32(price))
    g, row = C.best_columns(np.float32(y), np.float32(x), -f)
    f, g, arg, row = np.float64(f), np.float64(g), np.asarray(arg), np.asarray(row)
    cost = cdist(x, y)
    np.testing.assert_allclose(f, (cost + price).min(1), atol=1e-5)
    np.testing.assert_allclose(cost[np.arange(300), arg] + price[arg], f, atol=1e-5)
    np.testing.assert_allclose(g, (cost - f[:, None]).min(0), atol=1e-5)
    np.testing.assert_allclose(cost[row, np.arange(300)] - f[row], g, atol=1e-5)
    assert (f[:, None] + g[None, :] <= cost + 1e-5).all()
    # The second pass never loses: g >= -p, so the bound is at least the one-sided one.
    assert (g >= -price - 1e-5).all() and f.mean() + g.mean() >= f.mean() - price.mean() - 1e-6
    assert f.mean() + g.mean() <= lsa_emd(x, y) + 1e-5


@pytest.mark.parametrize("tiles, group", [((64, 1024), 128), ((128, 16384), 512), ((50, 700), 96)])
def test_best_columns_argmin_over_groups_and_padded_tiles(tiles, group):
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(1000, 3)), rng.normal(size=(1500, 3))  # not multiples of the tiles
    price = 0.3 * rng.normal(size=1500)
    f, arg = C.best_columns(np.float32(x), np.float32(y), np.float32(price), tiles, group)
    z = cdist(x, y) + price
    np.testing.assert_allclose(np.float64(f), z.min(1), atol=1e-5)
    np.testing.assert_allclose(z[np.arange(1000), np.asarray(arg)], z.min(1), atol=1e-5)


def test_add_edges_appends_new_edges_into_padding_and_widens_when_full():
    rng = np.random.default_rng(4)
    n = 40
    x, y = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    rows = rng.integers(n, size=200)
    cols = rng.integers(n, size=200)
    idx, cost = C.padded_graph(x, y, rows, cols, n)
    idx, cost = np.asarray(idx), np.asarray(cost)
    # Row 0 gets more new edges than its padding holds; some new edges are already present.
    new_r = np.concatenate([np.zeros(n, int), rows[:20], rng.integers(n, size=30)])
    new_c = np.concatenate([np.arange(n), cols[:20], rng.integers(n, size=30)])
    out_idx, out_cost = C.add_edges(idx, cost, x, y, new_r, new_c)
    assert out_idx.shape[1] % 16 == 0 and out_idx.shape[1] >= n
    fin = np.isfinite(out_cost)
    # Each row's edges come first, then padding.
    assert (np.sort(~fin, axis=1, kind="stable") == ~fin).all()
    got = {(i, int(j)) for i in range(n) for j in out_idx[i][fin[i]]}
    want = set(zip(np.concatenate([rows, new_r]).tolist(), np.concatenate([cols, new_c]).tolist()))
    assert got == want and fin.sum() == len(want)
    i, k = np.nonzero(fin)
    np.testing.assert_allclose(
        out_cost[i, k], np.linalg.norm(x[i] - y[out_idx[i, k]], axis=1), rtol=1e-6
    )


def displacement_chain(n: int = 60):
    """Points on a line; row i holds column i - 1, so row 0 is unassigned and the free column
    is the last one, n - 1 away. The optimum (LSA) shifts every row by one column back.
    -> x, y [n, 3], the graph idx, cost [n, K] of each row's 3 nearest columns, person [n]."""
    rng = np.random.default_rng(5)
    x = np.zeros((n, 3))
    x[:, 0] = np.arange(n)
    y = x + 0.01 * rng.normal(size=(n, 3))
    nb = np.clip(np.arange(n)[:, None] + np.array([-1, 0, 1]), 0, n - 1)
    idx, cost = C.padded_graph(x, y, np.repeat(np.arange(n), 3), nb.ravel(), n)
    return x, y, np.asarray(idx), np.asarray(cost, np.float64), np.arange(-1, n - 1)


def test_chain_repair_moves_mass_along_a_displacement_chain():
    n = 60
    x, y, idx, cost, person = displacement_chain(n)
    chains = C.chain_rows(idx, cost, np.zeros(n), person)
    assert np.array_equal(chains, np.arange(n))
    perm = C.complete_permutation(x, y, person, (idx, cost), chains=chains)
    value = np.linalg.norm(x - y[perm], axis=1).mean()
    np.testing.assert_allclose(value, lsa_emd(x, y), rtol=1e-12)
    # The neighbourhood of the unassigned row alone cannot reach the free column cheaply.
    near = C.complete_permutation(x, y, person, (idx, cost))
    assert np.linalg.norm(x - y[near], axis=1).mean() > value + 0.5


@pytest.mark.parametrize("start", ["empty", "partial"])
def test_shortest_path_completion_is_the_hungarian_optimum_with_a_tight_dual(start):
    # On the complete graph from nothing (the Hungarian method) or from half of some other
    # matching, the completion is LSA's optimum and its prices certify it over all pairs.
    rng = np.random.default_rng(3)
    n = 150
    x, y = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0.5, 0.0, 0.0]
    cost = cdist(x, y)
    person = np.full(n, -1)
    if start == "partial":
        keep = rng.random(n) < 0.5
        person[keep] = rng.permutation(n)[keep]  # arbitrary: rows not at their best restart
    full = np.tile(np.arange(n), (n, 1))
    perm, price = C.shortest_path_completion(full, cost, np.zeros(n), person)
    assert np.array_equal(np.sort(perm), np.arange(n))
    value = cost[np.arange(n), perm].mean()
    np.testing.assert_allclose(value, lsa_emd(x, y), rtol=1e-12)
    np.testing.assert_allclose(dual_lower_bound(x, y, price), value, rtol=1e-9)


def test_shortest_path_completion_moves_mass_along_a_displacement_chain():
    n = 60
    x, y, idx, cost, person = displacement_chain(n)
    # Prices p_j = j make that state complementary-slack (each row's column is its best
    # within the noise); the method needs a state like the auction's.
    price = np.arange(n, dtype=np.float64)
    perm, _ = C.shortest_path_completion(idx, cost, price, person, tol=0.05)
    np.testing.assert_allclose(
        np.linalg.norm(x - y[perm], axis=1).mean(), lsa_emd(x, y), rtol=1e-12
    )


def test_shortest_path_completion_says_when_the_graph_has_no_perfect_matching():
    idx = np.array([[0, 1], [0, 1], [0, 1]])
    cost = np.ones((3, 2))
    with pytest.raises(ValueError, match="no perfect matching"):
        C.shortest_path_completion(idx, cost, np.zeros(3), np.full(3, -1))


def full_auction(graph, eps: float, width: int):
    """One auction phase at eps from nothing to a full assignment -> (person [N] numpy, a
    permutation; price [N])."""
    n = graph.heavy.shape[0]
    person, price, _ = C.auction(
        graph,
        jnp.zeros(n),
        jnp.full(n, -1, jnp.int32),
        jnp.float32(eps),
        jnp.float32(10.0),
        jnp.int32(0),
        100_000,
        width,
    )
    person = np.asarray(person)
    assert np.array_equal(np.sort(person), np.arange(n))
    return person, price


def test_shortest_path_completion_keeps_an_auctions_eps_slack_rows(monkeypatch):
    # A float32 auction leaves its last bidders exactly eps-slack, which float32 rounding
    # reads a few ulps above eps: they are eps-optimal and must stay (2,500 of 16,384 rows
    # of a table pair were once re-solved for nothing).
    rng = np.random.default_rng(0)
    n, eps = 128, 1e-2
    x, y = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    idx = np.tile(np.arange(n, dtype=np.int32), (n, 1))
    cost = cdist(x, y).astype(np.float32)
    person, price = full_auction(C.tiers(idx, cost, 128), eps, width=n)
    searches, search = [], R.dijkstra
    monkeypatch.setattr(R, "dijkstra", lambda *a, **k: searches.append(1) or search(*a, **k))
    perm, _ = C.shortest_path_completion(idx, cost, np.asarray(price, np.float64), person, tol=eps)
    assert np.array_equal(perm, person) and not searches


@pytest.mark.parametrize("split", [8, 1000])
def test_auction_on_either_table_is_eps_optimal_and_slack_reads_both(split):
    # A sparse graph whose degrees straddle the split: light and heavy rows bid together.
    rng = np.random.default_rng(1)
    n, eps = 120, 1e-2
    x, y = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    cost = cdist(x, y)
    degree = rng.integers(4, 40, n)
    order = np.argsort(cost, axis=1)
    rows = np.concatenate([np.repeat(np.arange(n), degree), np.arange(n)])
    cols = np.concatenate([order[r, :d] for r, d in enumerate(degree)] + [rng.permutation(n)])
    idx, val = C.padded_graph(x, y, rows, cols, n)
    graph = C.tiers(idx, val, split)
    assert int(graph.heavy.sum()) == (np.isfinite(val).sum(1) > split).sum()
    person, price = full_auction(graph, eps, width=64)
    # eps-complementary slackness on the graph: within eps per row of its optimum
    ref, _ = C.shortest_path_completion(idx, val, np.zeros(n), np.full(n, -1))
    assert cost[np.arange(n), person].mean() <= cost[np.arange(n), ref].mean() + eps + 1e-6
    dense = C.tiers(idx, val, idx.shape[1])
    for a, b in zip(
        C.slack(graph, price, jnp.asarray(person)), C.slack(dense, price, jnp.asarray(person))
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(np.max(np.asarray(C.slack(graph, price, jnp.asarray(person))[0]))) <= eps * 1.01
