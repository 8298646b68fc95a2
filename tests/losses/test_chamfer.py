"""Chamfer (eq. 8, CD-L1, CD-L2) against scipy's cKDTree, finite differences and itself."""

import importlib
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcgjax.io import read_points
from dpcgjax.losses import chamfer

# The package re-exports the function under the module's name, so fetch the module itself.
chamfer_mod = importlib.import_module("dpcgjax.losses.chamfer")

BACKENDS = ("kdtree", "brute")
VARIANTS = ("paper", "l1", "l2")


def ref_chamfer(x, y, variant):
    """Float64 chamfer of one pair x: [N, 3], y: [M, 3] from cKDTree distances."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    d1 = cKDTree(y).query(x)[0]
    d2 = cKDTree(x).query(y)[0]
    if variant == "l2":
        return np.mean(d1**2) + np.mean(d2**2)
    total = d1.mean() + d2.mean()
    return total / 2 if variant == "l1" else total


def ref_batch(x, y, variant):
    return np.array([ref_chamfer(a, b, variant) for a, b in zip(x, y)])


def clouds(seed, b, n, m):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(b, n, 3)).astype(np.float32)
    y = (rng.normal(size=(b, m, 3)) * 0.8 + 0.1).astype(np.float32)
    return x, y


@pytest.fixture
def small_tiles(monkeypatch):
    """Tiles of 8 x 8 so small clouds take many blocks, with padding in both directions."""
    monkeypatch.setattr(chamfer_mod, "_TILE", {"cpu": (8, 64)})


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,m", [(64, 64), (50, 37)])
def test_every_variant_matches_ckdtree(backend, n, m, small_tiles):
    x, y = clouds(0, 3, n, m)
    for variant in VARIANTS:
        got = np.asarray(chamfer(x, y, variant, backend=backend))
        assert got.shape == (3,)
        np.testing.assert_allclose(got, ref_batch(x, y, variant), rtol=1e-5)


def test_variants_relate_as_defined():
    x, y = clouds(1, 2, 40, 30)
    paper, l1 = chamfer(x, y, "paper"), chamfer(x, y, "l1")
    np.testing.assert_allclose(paper, 2 * l1, rtol=1e-6)
    assert not np.allclose(chamfer(x, y, "l2"), paper)


@pytest.fixture(scope="module")
def real_scans(example_scans):
    return [read_points(example_scans / f"{name}.pcd") for name in ("car", "chair", "lamp")]


def test_real_scans_padded_batch_matches_ckdtree(real_scans):
    """Real PCN scans of different sizes, padded into one batch with masks (garbage padding)."""
    car, chair, lamp = real_scans
    xs, ys = [car, chair], [lamp, car]

    def pad(clouds_):
        size = max(len(c) for c in clouds_)
        out = np.full(
            (len(clouds_), size, 3), 1e3, np.float32
        )  # far padding would dominate if used
        mask = np.zeros((len(clouds_), size), bool)
        for i, c in enumerate(clouds_):
            out[i, : len(c)], mask[i, : len(c)] = c, True
        return out, mask

    (x, xm), (y, ym) = pad(xs), pad(ys)
    want = np.array([ref_chamfer(a, b, "l1") for a, b in zip(xs, ys)])
    for backend in BACKENDS:
        got = chamfer(x, y, "l1", x_mask=xm, y_mask=ym, backend=backend)
        np.testing.assert_allclose(got, want, rtol=1e-5)


def test_near_coincident_clouds_keep_float32_precision():
    """Neighbours 1e-5 apart at radius ~1: exact differences, not |x|^2+|y|^2-2xy."""
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1, 300, 3)).astype(np.float32)
    y = (x + rng.normal(size=x.shape) * 1e-5).astype(np.float32)
    want = ref_batch(x, y, "paper")
    assert want[0] < 1e-4
    for backend in BACKENDS:
        np.testing.assert_allclose(chamfer(x, y, backend=backend), want, rtol=1e-4)


def test_brute_and_kdtree_pick_equally_near_neighbours(small_tiles):
    x, y = clouds(3, 2, 45, 70)
    ik, jk = chamfer_mod.nearest_indices(x, y, backend="kdtree")
    ib, jb = chamfer_mod.nearest_indices(x, y, backend="brute")
    near = lambda p, q, i: np.linalg.norm(
        p - np.take_along_axis(q, np.asarray(i)[..., None], 1), axis=-1
    )
    np.testing.assert_allclose(near(x, y, ib), near(x, y, ik), rtol=1e-6)
    np.testing.assert_allclose(near(y, x, jb), near(y, x, jk), rtol=1e-6)
    assert (np.asarray(ib) == np.asarray(ik)).mean() > 0.99  # random clouds: no ties expected


def fd_grad(f, a, eps=1e-4):
    """Central differences of a float64 scalar function of a: [N, 3]."""
    g = np.zeros_like(a)
    for idx in np.ndindex(a.shape):
        e = np.zeros_like(a)
        e[idx] = eps
        g[idx] = (f(a + e) - f(a - e)) / (2 * eps)
    return g


@pytest.mark.parametrize("variant", VARIANTS)
def test_gradients_match_finite_differences(variant):
    x, y = clouds(4, 1, 10, 7)
    x64, y64 = x[0].astype(np.float64), y[0].astype(np.float64)
    want_x = fd_grad(lambda a: ref_chamfer(a, y64, variant), x64)
    want_y = fd_grad(lambda b: ref_chamfer(x64, b, variant), y64)
    for backend in BACKENDS:
        gx, gy = jax.grad(
            lambda a, b, backend=backend: chamfer(a, b, variant, backend=backend)[0], argnums=(0, 1)
        )(x, y)
        np.testing.assert_allclose(gx[0], want_x, atol=2e-4, rtol=1e-3)
        np.testing.assert_allclose(gy[0], want_y, atol=2e-4, rtol=1e-3)
        assert np.abs(gx).sum() > 0 and np.abs(gy).sum() > 0


def test_gradient_of_identical_clouds_is_zero_not_nan():
    x, _ = clouds(5, 2, 20, 1)
    g = jax.grad(lambda a: chamfer(a, a).sum())(jnp.asarray(x))
    assert np.isfinite(g).all() and np.abs(g).max() == 0
    assert float(chamfer(x, x).max()) == 0


def test_masked_points_get_no_gradient():
    x, y = clouds(6, 1, 12, 9)
    xm = np.ones((1, 12), bool)
    xm[0, -3:] = False
    g = jax.grad(lambda a: chamfer(a, y, x_mask=xm)[0])(jnp.asarray(x))
    assert np.abs(g[0, -3:]).max() == 0 and np.abs(g[0, :-3]).max() > 0


class _CompileCounter(logging.Handler):
    def __init__(self):
        super().__init__()
        self.names = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.names.append(msg.split(" ")[1])


def count_compiles(fn):
    """Names of the jit computations compiled while running fn (optax's log_compiles idea)."""
    counter, logger = _CompileCounter(), logging.getLogger("jax")
    logger.addHandler(counter)
    try:
        with jax.log_compiles():
            fn()
    finally:
        logger.removeHandler(counter)
    return counter.names


@pytest.mark.parametrize("backend", BACKENDS)
def test_compiles_once_for_repeated_same_shape_calls(backend):
    shape = (2, 23, 17)  # a shape no other test uses, so the first call must compile
    first = count_compiles(lambda: chamfer(*clouds(7, *shape), backend=backend).block_until_ready())
    assert sum("_chamfer" in n for n in first) == 1
    again = count_compiles(
        lambda: [chamfer(*clouds(s, *shape), backend=backend).block_until_ready() for s in (8, 9)]
    )
    assert again == []


@pytest.mark.parametrize("backend", BACKENDS)
def test_inside_jit_and_vmap(backend):
    x, y = clouds(10, 2, 30, 20)
    xs = np.stack([x, x[::-1], x * 1.5])  # [3, B, N, 3]
    want = np.stack([ref_batch(a, y, "l2") for a in xs])
    f = jax.jit(jax.vmap(lambda a, b: chamfer(a, b, "l2", backend=backend), in_axes=(0, None)))
    np.testing.assert_allclose(f(xs, y), want, rtol=1e-5)
    # A per-pair function vmapped over the batch, with a gradient through it.
    pair = lambda a, b: chamfer(a[None], b[None], "l2", backend=backend)[0]
    np.testing.assert_allclose(jax.jit(jax.vmap(pair))(x, y), ref_batch(x, y, "l2"), rtol=1e-5)
    g = jax.jit(jax.vmap(jax.grad(pair)))(x, y)
    g_direct = jax.grad(lambda a: chamfer(a, y, "l2", backend=backend).sum())(jnp.asarray(x))
    np.testing.assert_allclose(g, g_direct, rtol=1e-5, atol=1e-7)


def test_auto_backend_is_kdtree_on_cpu():
    assert chamfer_mod._resolve_backend("auto") == "kdtree"


@pytest.mark.parametrize(
    "x,y,kwargs,match",
    [
        (np.zeros((5, 3)), np.zeros((1, 5, 3)), {}, "rank 3"),
        (np.zeros((1, 5, 2)), np.zeros((1, 5, 3)), {}, "3 coordinates"),
        (np.zeros((2, 5, 3)), np.zeros((3, 5, 3)), {}, "same batch size"),
        (np.zeros((1, 0, 3)), np.zeros((1, 5, 3)), {}, "empty cloud"),
        (np.full((1, 5, 3), np.nan), np.zeros((1, 5, 3)), {}, "NaN or inf"),
        (np.zeros((1, 5, 3)), np.full((1, 5, 3), np.inf), {}, "NaN or inf"),
        (np.zeros((1, 5, 3)), np.zeros((1, 5, 3)), {"variant": "l3"}, "variant"),
        (np.zeros((1, 5, 3)), np.zeros((1, 5, 3)), {"backend": "gpu"}, "backend"),
        (
            np.zeros((1, 5, 3)),
            np.zeros((1, 5, 3)),
            {"x_mask": np.ones((1, 4), bool)},
            r"x_mask must have shape \(1, 5\)",
        ),
        (
            np.zeros((1, 5, 3)),
            np.zeros((1, 5, 3)),
            {"y_mask": np.zeros((1, 5), bool)},
            "no valid points",
        ),
    ],
)
def test_bad_input_raises_clear_value_error(x, y, kwargs, match):
    with pytest.raises(ValueError, match=match):
        chamfer(x, y, **kwargs)
