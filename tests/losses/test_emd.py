"""EMD (eq. 7) against scipy's exact assignment, finite differences and its own paths."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from dpcgjax.losses import emd
from tests.helpers import SHAPES, lsa_emd, surface_pair

E = importlib.import_module("dpcgjax.losses.emd")  # the module (the package exports the function)


def exact(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Independent reference: scipy LSA per pair (`lsa_emd`) -> [B]."""
    return np.asarray([lsa_emd(a, b) for a, b in zip(x, y)])


def batch(n: int, kinds=("near", "far"), shapes=SHAPES):
    pairs = [
        surface_pair(s, n, k, seed=i)
        for i, (s, k) in enumerate((s, k) for s in shapes for k in kinds)
    ]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


@pytest.fixture(scope="module")
def clouds512():
    x, y = batch(512)
    return x, y, exact(x, y)


def test_eval_default_is_exact_at_small_n(clouds512):
    x, y, ref = clouds512
    np.testing.assert_allclose(np.asarray(emd(x, y)), ref, rtol=1e-5)


def test_sparse_method_within_1pct_and_certified(clouds512):
    x, y, ref = clouds512
    value, lower, upper = (np.asarray(v) for v in emd(x, y, method="sparse", return_bounds=True))
    np.testing.assert_allclose(value, ref, rtol=0.01)
    assert np.all(lower <= ref * (1 + 1e-5)) and np.all(upper >= ref * (1 - 1e-5))


def test_sparse_method_on_larger_far_pairs():
    # At 2048 a far pair moves points past their 16 nearest neighbours: the predicted
    # destinations must carry the candidates.
    x, y = batch(2048, kinds=("far",), shapes=("torus",))
    np.testing.assert_allclose(np.asarray(emd(x, y, method="sparse")), exact(x, y), rtol=0.01)


def test_dense_sinkhorn_within_1pct_and_bounds(clouds512):
    x, y, ref = clouds512
    value, lower, upper = (
        np.asarray(v) for v in emd(x, y, method="sinkhorn", eps_end=1e-3, return_bounds=True)
    )
    np.testing.assert_allclose(value, ref, rtol=0.01)
    assert np.all(lower <= ref * (1 + 1e-5)), (lower, ref)
    assert np.all(upper >= ref * (1 - 1e-5)), (upper, ref)
    assert np.all(upper - lower > 0)


def test_c_transform_bound_is_a_lower_bound_for_any_potential():
    x, y = surface_pair("box", 200, "far", seed=3)
    ref = exact(x[None], y[None])[0]
    for seed in range(3):
        g = jnp.asarray(np.random.default_rng(seed).normal(size=200), jnp.float32)
        assert float(E.c_transform_bound(jnp.asarray(x), jnp.asarray(y), g, (200, 200))) <= ref * (
            1 + 1e-6
        )


def test_train_mode_ranks_near_below_far():
    for shape in SHAPES:
        x, yn = surface_pair(shape, 256, "near", seed=1)
        _, yf = surface_pair(shape, 256, "far", seed=1)
        v = np.asarray(emd(np.stack([x, x]), np.stack([yn, yf]), mode="train"))
        assert v[0] < v[1], (shape, v)


def test_train_mode_ranks_like_exact_over_shifts():
    shifts = (0.0, 0.05, 0.1, 0.2, 0.4)
    pairs = [surface_pair("torus", 256, "far", seed=0, shift=s) for s in shifts]
    x, y = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    ref = exact(x, y)
    train = np.asarray(emd(x, y, mode="train"))
    assert np.all(np.diff(ref) > 0)
    np.testing.assert_array_equal(np.argsort(train), np.argsort(ref))


# Converged, so the envelope gradient is exact; a fixed length scale, so epsilon is the same
# at x +- h v (by default it follows the diameter, which moves with x): eps = 0.05 * 2.0.
CONVERGED = dict(eps_start=1.0, eps_end=0.05, sweeps=20, final_sweeps=400, scale=2.0)


def assert_train_gradient_matches_fd(seed: int, **opts) -> np.ndarray:
    """jax.grad of emd(mode="train", **opts) against central differences along 3 random
    directions, in float64, on a 24-point sphere pair -> the gradient."""
    x, y = (a[None] for a in surface_pair("sphere", 24, "far", seed=5))
    with jax.enable_x64(True):
        xj, yj = jnp.asarray(x, jnp.float64), jnp.asarray(y, jnp.float64)
        f = lambda a: emd(a, yj, mode="train", **opts).sum()
        grad = np.asarray(jax.grad(f)(xj))
        rng = np.random.default_rng(seed)
        for _ in range(3):
            v = rng.normal(size=xj.shape)
            h = 1e-5
            fd = (float(f(xj + h * v)) - float(f(xj - h * v))) / (2 * h)
            np.testing.assert_allclose(np.sum(grad * v), fd, rtol=1e-4, atol=1e-8)
    return grad


def test_gradient_matches_finite_differences():
    assert assert_train_gradient_matches_fd(0, **CONVERGED).dtype == np.float64


def test_gradient_points_along_exact_matching():
    # The training gradient should pull each point toward its exact match.
    x, y = surface_pair("torus", 256, "far", seed=2)
    g = np.asarray(jax.grad(lambda a: emd(a, y[None], mode="train").sum())(jnp.asarray(x[None])))[0]
    _, col = linear_sum_assignment(cdist(x.astype(np.float64), y.astype(np.float64)))
    d = x - y[col]
    ref = d / np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.sum(g * ref) / np.linalg.norm(g) / np.linalg.norm(ref)
    assert cos > 0.7, cos


def entropic_ot(x: np.ndarray, y: np.ndarray, eps: float, iters: int = 3000) -> float:
    """Independent reference: plain float64 log-domain Sinkhorn (uniform weights) to
    convergence -> the entropic OT value mean f + mean g."""
    from scipy.special import logsumexp

    cost = cdist(x.astype(np.float64), y.astype(np.float64))
    f, g = np.zeros(len(x)), np.zeros(len(y))
    for _ in range(iters):
        f = -eps * (logsumexp((g[None] - cost) / eps, axis=1) - np.log(len(y)))
        g = -eps * (logsumexp((f[:, None] - cost) / eps, axis=0) - np.log(len(x)))
    return float(f.mean() + g.mean())


def test_debiased_readout_is_the_sinkhorn_divergence():
    x, y = surface_pair("torus", 64, "far", seed=3)
    eps = 0.05 * 2.0
    ref = entropic_ot(x, y, eps) - 0.5 * (entropic_ot(x, x, eps) + entropic_ot(y, y, eps))
    with jax.enable_x64(True):
        got = emd(x[None], y[None], mode="train", readout="debiased", **CONVERGED)
        same = emd(x[None], x[None], mode="train", readout="debiased", **CONVERGED)
        biased = emd(x[None], x[None], mode="train", **CONVERGED)
    np.testing.assert_allclose(float(got[0]), ref, rtol=1e-6)
    assert abs(float(same[0])) < 1e-9 < float(biased[0])  # 0 at x = y, where OT_eps is not


def test_debiased_gradient_matches_finite_differences():
    # the self-terms converge more slowly than the pair: more final sweeps
    assert_train_gradient_matches_fd(1, **dict(CONVERGED, final_sweeps=1500), readout="debiased")


def test_tiled_and_dense_paths_agree():
    x, y = batch(300, kinds=("far",), shapes=("box", "sphere"))  # 300: not a multiple of the tiles
    opts = dict(method="sinkhorn", eps_end=0.01, sweeps=5, final_sweeps=20)
    tiled = dict(opts, tile_threshold=64, tile_rows=64, tile_cols=128)
    for readout in ("lower", "entropic", "debiased"):
        dense_v = np.asarray(emd(x, y, readout=readout, **opts))
        tiled_v = np.asarray(emd(x, y, readout=readout, **tiled))
        # atol: the debiased value is a difference of three float32 solves
        np.testing.assert_allclose(tiled_v, dense_v, rtol=1e-4, atol=5e-5)
    grad = lambda o: np.asarray(
        jax.grad(lambda a: emd(a, y, mode="train", **o).sum())(jnp.asarray(x))
    )
    train = dict(eps_end=0.05)
    np.testing.assert_allclose(
        grad(dict(train, tile_threshold=64, tile_rows=64, tile_cols=128)),
        grad(train),
        rtol=1e-3,
        atol=1e-7,
    )
    _, lo_d, up_d = emd(x, y, return_bounds=True, **opts)
    _, lo_t, up_t = emd(x, y, return_bounds=True, **tiled)
    np.testing.assert_allclose(np.asarray(lo_t), np.asarray(lo_d), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(up_t), np.asarray(up_d), rtol=1e-4)


def test_bounds_come_as_a_typed_result(clouds512):
    x, y, ref = clouds512
    out = emd(x[:2], y[:2], return_bounds=True)
    assert isinstance(out, E.EMDResult)
    np.testing.assert_allclose(np.asarray(out.value), ref[:2], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.lower), np.asarray(out.value))
    value, lower, upper = out  # still unpacks like the tuple it was
    assert value.shape == lower.shape == upper.shape == (2,)


def test_one_compile_for_repeated_calls():
    x, y = batch(128, kinds=("near",), shapes=("sphere",))
    step = jax.jit(jax.value_and_grad(lambda a, b: emd(a, b, mode="train").sum()))
    step(x, y)
    before = step._cache_size()
    for seed in range(3):
        step(x + 1e-3 * seed, y)
    assert step._cache_size() == before == 1
    emd(x, y, method="sinkhorn")
    size = E.sinkhorn_emd._cache_size()
    emd(x + 0.01, y, method="sinkhorn")
    assert E.sinkhorn_emd._cache_size() == size


def test_exact_method_under_jit():
    x, y = batch(64, kinds=("far",), shapes=("torus",))
    np.testing.assert_allclose(
        np.asarray(jax.jit(lambda a, b: emd(a, b, method="exact"))(x, y)), exact(x, y), rtol=1e-5
    )


@pytest.mark.parametrize(
    "x_shape, y_shape, match",
    [
        ((16, 3), (16, 3), "rank 3"),
        ((1, 16, 2), (1, 16, 2), "3 coordinates"),
        ((1, 16, 3), (1, 17, 3), "equal-size"),
        ((2, 16, 3), (1, 16, 3), "same batch size"),
        ((1, 0, 3), (1, 0, 3), "empty"),
    ],
)
def test_bad_shapes_raise(x_shape, y_shape, match):
    with pytest.raises(ValueError, match=match):
        emd(np.zeros(x_shape, np.float32), np.zeros(y_shape, np.float32))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_raises(bad):
    x = np.zeros((1, 8, 3), np.float32)
    x[0, 3, 1] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        emd(x, np.zeros((1, 8, 3), np.float32))


def test_bad_options_raise():
    x = np.random.default_rng(0).normal(size=(1, 8, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="unknown EMD option"):
        emd(x, x, eps=0.1)
    with pytest.raises(ValueError, match="mode"):
        emd(x, x, mode="fast")
    with pytest.raises(ValueError, match="gradient"):
        emd(x, x, mode="train", method="exact")
    with pytest.raises(ValueError, match="eps_end"):
        emd(x, x, eps_end=2.0)
    with pytest.raises(ValueError, match="candidates must be one of"):
        emd(x, x, method="certified", candidates="knn")
    with pytest.raises(ValueError, match="k_match must be a positive"):
        emd(x, x, method="certified", k_match=0)
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda a: emd(a, a, method="sparse"))(x)
    # options are per method: a certified option means nothing to the exact solver or the
    # Sinkhorn, but "auto" in eval may run either, so it takes both
    with pytest.raises(ValueError, match="for method='exact'"):
        emd(x, x, method="exact", gap=0.01)
    with pytest.raises(ValueError, match="unknown EMD option"):
        emd(x, x, method="sinkhorn", rounds=3)
    with pytest.raises(ValueError, match="method must be one of"):
        emd(x, x, method="lsa")
    np.testing.assert_allclose(np.asarray(emd(x, x, gap=0.005, eps_end=1e-3)), 0.0, atol=1e-6)


@pytest.mark.parametrize("method", ["exact", "sinkhorn", "sparse", "certified"])
def test_every_method_returns_an_emd_result(method):
    x, y = batch(256, kinds=("far", "near"), shapes=("torus",))
    ref = exact(x, y)
    out = emd(x, y, method=method, return_bounds=True)
    assert isinstance(out, E.EMDResult) and out.method == method
    lower, upper = np.asarray(out.lower), np.asarray(out.upper)
    assert np.all(lower <= ref * (1 + 1e-5)) and np.all(upper >= ref * (1 - 1e-5))
    np.testing.assert_array_equal(np.asarray(emd(x, y, method=method)), np.asarray(out.value))
    if method == "certified":
        assert [b.rounds for b in out.brackets] == np.asarray(out.rounds).tolist()
        assert np.asarray(out.converged).all() and np.all(np.asarray(out.gap) <= 0.01)
        for i, b in enumerate(out.brackets):  # the Bracket's permutation gives the upper bound
            cost = np.linalg.norm(np.float64(x[i]) - np.float64(y[i][b.perm]), axis=1).mean()
            assert cost == pytest.approx(b.upper, rel=1e-12)
    if method == "sinkhorn":
        assert np.asarray(out.rounds).tolist() == [len(E.eps_schedule(E.SinkhornOptions()))] * 2
    if method == "exact":
        assert np.asarray(out.converged).all() and out.rounds is None


def test_emd_result_passes_through_jit():
    x, y = batch(128, kinds=("far",), shapes=("torus",))
    out = jax.jit(lambda a, b: emd(a, b, method="sinkhorn", return_bounds=True))(x, y)
    assert isinstance(out, E.EMDResult) and out.method == "sinkhorn"
    np.testing.assert_allclose(np.asarray(out.value), np.asarray(emd(x, y, method="sinkhorn")))


def test_options_presets():
    assert E.options_for("sinkhorn", "train") == E.TRAIN and E.TRAIN.readout == "entropic"
    assert E.options_for("sinkhorn") == E.SinkhornOptions()
    assert E.SinkhornOptions().readout == "lower"
    assert E.options_for("sinkhorn", "train", eps_end=0.02).eps_end == 0.02
    assert E.options_for("certified", gap=0.005) == E.CertifiedOptions(gap=0.005)
    with pytest.raises(ValueError, match="for method 'sparse'"):
        E.options_for("sparse", gap=0.005)  # a certified option
    with pytest.raises(ValueError, match="options are per method"):
        E.options_for("exact")
    sched = E.eps_schedule(E.TRAIN)
    assert sched[0] == pytest.approx(E.TRAIN.eps_start) and sched[-1] == pytest.approx(
        E.TRAIN.eps_end
    )
    assert np.all(np.diff(sched) <= 0)


def test_exact_pairs_keep_their_order_across_threads():
    # the host solves a batch's pairs on a thread per core: each value must land at its pair
    x, y = batch(128, kinds=("near", "far"), shapes=("torus",))
    x = np.concatenate([x, x[:1] * np.nan, x[::-1]])
    y = np.concatenate([y, y[:1], y[::-1]])
    got = np.asarray(jax.jit(lambda a, b: emd(a, b, method="exact"))(x, y))
    ref = exact(np.delete(x, 2, 0), np.delete(y, 2, 0))
    assert np.isnan(got[2])
    np.testing.assert_allclose(np.delete(got, 2), ref, rtol=1e-5)
