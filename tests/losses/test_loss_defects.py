"""No silent wrong values from the losses: eval-mode EMD refuses jax.grad, and NaN in gives NaN
out under jit (a clear error where the inputs are concrete), on every EMD and chamfer path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpcgjax.losses import chamfer, emd


def _pair(n=64, b=2, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(b, n, 3)).astype(np.float32), rng.normal(size=(b, n, 3)).astype(
        np.float32
    )


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"method": "sinkhorn"},
        {"exact_max": 16},  # "auto" above exact_max: the Sinkhorn's lower bound under tracing
        {"method": "sparse"},  # the host methods cannot see a tracer: a refusal naming train
        {"method": "certified"},
    ],
)
@pytest.mark.parametrize("jit", [False, True])
def test_grad_of_eval_emd_raises_instead_of_zeros(options, jit):
    x, y = _pair()
    fn = jax.grad(lambda a: emd(a, y, **options).sum())
    with pytest.raises(ValueError, match="mode='train'"):
        (jax.jit(fn) if jit else fn)(x)


@pytest.mark.parametrize("method", ["sparse", "certified"])
def test_concrete_inputs_reach_the_host_methods(method):
    """Outside a trace the same options run the host solver they name (the refusal above is
    about tracers, not about the method)."""
    x, y = _pair()
    out = emd(x, y, method=method, return_bounds=True)
    ref = np.asarray(emd(x, y, method="exact"))
    assert out.method == method
    assert np.all(np.asarray(out.lower) <= ref * (1 + 1e-5))
    assert np.all(np.asarray(out.upper) >= ref * (1 - 1e-5))


def test_eval_emd_as_a_metric_beside_a_gradient_still_works():
    """Evaluated inside a differentiated function (as an aux output) it is only a value."""
    x, y = _pair()
    grads, value = jax.jit(jax.grad(lambda a: (jnp.sum(a**2), emd(a, y)), has_aux=True))(x)
    np.testing.assert_allclose(np.asarray(value), np.asarray(emd(x, y)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(grads), 2 * x, rtol=1e-6)


def _with_nan(a, b=0):
    a = a.copy()
    a[b, 5, 1] = np.nan
    return a


@pytest.mark.parametrize(
    "name, fn",
    [
        ("emd exact", lambda a, b: emd(a, b)),
        ("emd sinkhorn", lambda a, b: emd(a, b, method="sinkhorn")),
        ("emd train", lambda a, b: emd(a, b, mode="train")),
        ("chamfer kdtree", lambda a, b: chamfer(a, b, backend="kdtree")),
        ("chamfer brute", lambda a, b: chamfer(a, b, backend="brute")),
        ("chamfer brute l1", lambda a, b: chamfer(a, b, variant="l1", backend="brute")),
        ("chamfer kdtree l2", lambda a, b: chamfer(a, b, variant="l2", backend="kdtree")),
    ],
)
def test_nan_in_gives_nan_out_under_jit(name, fn):
    x, y = _pair()
    out = np.asarray(jax.jit(fn)(_with_nan(x, b=1), y))
    assert np.isfinite(out[0]) and np.isnan(out[1]), (name, out)
    out = np.asarray(jax.jit(fn)(x, _with_nan(y, b=0)))
    assert np.isnan(out[0]) and np.isfinite(out[1]), (name, out)


def test_nan_in_concrete_inputs_is_a_clear_error():
    x, y = _pair()
    for fn in (emd, chamfer):
        with pytest.raises(ValueError, match="NaN"):
            fn(_with_nan(x), y)


def test_masked_nan_padding_does_not_poison_chamfer():
    """Padding (mask False) is excluded, whatever its coordinates hold."""
    x, y = _pair(b=1)
    xm = np.ones((1, 64), bool)
    xm[0, 5] = False
    clean = chamfer(np.delete(x, 5, axis=1), y, backend="brute")
    for backend in ("brute", "kdtree"):
        got = jax.jit(lambda a, b, m, backend=backend: chamfer(a, b, x_mask=m, backend=backend))(
            _with_nan(x, 0), y, xm
        )
        np.testing.assert_allclose(np.asarray(got), np.asarray(clean), rtol=1e-5)


@pytest.mark.parametrize("backend", ["brute", "kdtree"])
def test_masked_nan_padding_of_concrete_inputs_is_no_error(backend):
    """Outside jit the NaN check reads the valid points only: padding counts for nothing in
    the value or the gradient; NaN in a valid point is still refused."""
    x, y = _pair(b=1)
    xm = np.ones((1, 64), bool)
    xm[0, 5] = False
    clean = np.asarray(chamfer(np.delete(x, 5, axis=1), y, backend="brute"))
    got = chamfer(_with_nan(x, 0), y, x_mask=xm, backend=backend)
    np.testing.assert_allclose(np.asarray(got), clean, rtol=1e-5)
    grad = jax.grad(lambda b: chamfer(_with_nan(x, 0), b, x_mask=xm, backend=backend).sum())(y)
    assert np.isfinite(np.asarray(grad)).all()
    ym = np.ones((1, 64), bool)
    with pytest.raises(ValueError, match="y contains NaN"):
        chamfer(x, _with_nan(y, 0), y_mask=ym, backend=backend)
