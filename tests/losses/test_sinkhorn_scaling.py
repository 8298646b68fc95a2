"""The dense Sinkhorn's absorbed scaling form against a float64 log-domain reference, the
log-domain path it replaces, and scipy's exact assignment."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

from dpcgjax.losses.emd import emd
from dpcgjax.losses.emd import sinkhorn as S
from dpcgjax.losses.emd.options import PRESETS, eps_schedule
from tests.helpers import lsa_emd, surface_pair


def reference_potentials(x, y, schedule, omega):
    """Float64 numpy log-domain Sinkhorn: the iteration `sinkhorn_potentials` documents."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    both = np.concatenate([x, y])
    diam = np.linalg.norm(both.max(0) - both.min(0))
    cost = np.linalg.norm(x[:, None] - y[None], axis=-1)
    n, m = cost.shape

    def rows(g, e):
        return -e * logsumexp((g[None, :] - cost) / e, axis=1) + e * np.log(m)

    def cols(f, e):
        return -e * logsumexp((f[:, None] - cost) / e, axis=0) + e * np.log(n)

    f, g = np.zeros(n), np.zeros(m)
    eps = np.asarray(schedule, np.float64) * diam
    for e in eps[:-1]:
        f = (1 - omega) * f + omega * rows(g, e)
        g = (1 - omega) * g + omega * cols(f, e)
    f = rows(g, eps[-1])
    return f, cols(f, eps[-1])


def _potentials(x, y, schedule, omega):
    fn = jax.jit(lambda a, b: S.sinkhorn_potentials(a, b, schedule, omega=omega)[:2])
    return tuple(np.asarray(p) for p in fn(jnp.asarray(x), jnp.asarray(y)))


def _centred_pair(shape, n, kind, seed, m=None):
    x, y = surface_pair(shape, n, kind, seed=seed)
    if m is not None:
        y = surface_pair(shape, m, kind, seed=seed + 1)[1]
    c = np.concatenate([x, y]).mean(0)
    return (x - c).astype(np.float32), (y - c).astype(np.float32)


@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("m", [None, 384])
def test_scaling_form_matches_float64_log_domain(mode, m):
    opts = PRESETS[mode]
    x, y = _centred_pair("torus", 512, "far", seed=3, m=m)
    sched = eps_schedule(opts)
    f, g = _potentials(x, y, sched, opts.omega)
    rf, rg = reference_potentials(x, y, sched, opts.omega)
    # The log-domain float32 path (a traced schedule takes it) sets the noise floor.
    lf, lg = _potentials(x, y, jnp.asarray(sched), opts.omega)
    floor = max(np.abs(lf - rf).max(), np.abs(lg - rg).max())
    err = max(np.abs(f - rf).max(), np.abs(g - rg).max())
    assert err <= max(4 * floor, 1e-5), (err, floor)


def test_runs_cover_the_schedule():
    for opts in PRESETS.values():
        sched = eps_schedule(opts)
        runs = S._runs(sched)
        assert sum(r[1] for r in runs) == len(sched) - 1
        assert [r[2] for r in runs] == [False] * (len(runs) - 1) + [True]
        assert all(0 <= r[1] <= S.ABSORB_EVERY for r in runs)
        assert runs[-1][0] == np.float32(sched[-1])
        flat = [e for e, k, _ in runs for _ in range(k)]
        np.testing.assert_array_equal(flat, sched[:-1])


def test_out_of_range_kernel_falls_back_to_the_log_domain():
    # A tiny first epsilon and an outlier: exp(-C / eps) underflows in the outlier's whole
    # column, so the scaling form alone would give an infinite potential.
    x, y = _centred_pair("sphere", 64, "near", seed=1)
    y[0] += 3.0
    sched = np.asarray([1e-3] * 4, np.float32)
    both = np.concatenate([x, y])
    diam = np.linalg.norm(both.max(0) - both.min(0))
    cost = np.linalg.norm(x[:, None] - y[None], axis=-1)
    assert not np.exp(-cost / (1e-3 * diam)).astype(np.float32)[:, 0].any()
    f, g = _potentials(x, y, sched, 1.5)
    assert np.isfinite(f).all() and np.isfinite(g).all()
    lf, lg = _potentials(x, y, jnp.asarray(sched), 1.5)
    np.testing.assert_allclose(f, lf, rtol=0, atol=1e-6)
    np.testing.assert_allclose(g, lg, rtol=0, atol=1e-6)


def test_training_loss_matches_reference_and_bounds_exact_emd():
    pairs = [_centred_pair("torus", 512, k, seed=i) for i, k in enumerate(["far", "near"])]
    x, y = (np.stack(p) for p in zip(*pairs))
    opts = PRESETS["train"]
    # The training loss is the entropic dual mean f + mean g: the float64 reference's.
    train = np.asarray(emd(x, y, mode="train"))
    ref = [
        np.mean(rf) + np.mean(rg)
        for rf, rg in (
            reference_potentials(a, b, eps_schedule(opts), opts.omega) for a, b in zip(x, y)
        )
    ]
    np.testing.assert_allclose(train, ref, rtol=1e-5)
    # OT_eps >= OT: never below the exact EMD of scipy's assignment.
    lsa = np.asarray([lsa_emd(a, b) for a, b in zip(x, y)])
    assert np.all(train >= lsa * (1 - 1e-5)), (train, lsa)


def test_training_gradient_same_as_the_log_domain_path():
    # The gradient code is the envelope theorem's on the returned potentials (test_emd checks
    # it against finite differences); here: the same potentials give the same gradient.
    x, y = _centred_pair("torus", 256, "far", seed=4)
    opts = PRESETS["train"]

    def grad(schedule):
        def loss(a):
            f, g, eps = S.sinkhorn_potentials(a, jnp.asarray(y), schedule, omega=opts.omega)
            f, g, eps = jax.lax.stop_gradient((f, g, eps))
            return S.entropic_value(a, jnp.asarray(y), f, g, eps, (256, 256))

        return np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(x)))

    new, old = grad(eps_schedule(opts)), grad(jnp.asarray(eps_schedule(opts)))
    np.testing.assert_allclose(new, old, rtol=0, atol=1e-4 * np.abs(old).max())
