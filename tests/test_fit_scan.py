"""`complete_batch(fit_steps=...)`: each cloud keeps the step of G whose completion lies nearest
its scan, checked against decodes made one by one and a KD-tree."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcgjax.api import Completer
from dpcgjax.completion import FIT_STEPS, complete_batch, decode, encode, generate, scan_distance


def test_scan_distance_matches_a_kd_tree_and_skips_padding():
    rng = np.random.default_rng(0)
    scan = rng.normal(size=(3, 50, 3)).astype(np.float32)
    cloud = rng.normal(size=(3, 200, 3)).astype(np.float32)
    mask = rng.random((3, 50)) < 0.7
    scan[~mask] = 100.0  # padding far away: counted, it would dominate the mean
    got = np.asarray(scan_distance(jnp.asarray(scan), jnp.asarray(mask), jnp.asarray(cloud)))
    want = [cKDTree(c).query(s[m])[0].mean() for s, m, c in zip(scan, mask, cloud)]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_each_cloud_keeps_the_step_nearest_its_scan(tiny_weights):
    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    m = ed_cfg.model
    pts = np.random.default_rng(1).uniform(-0.4, 0.4, (4, ed_cfg.data.n_input, 3))
    pts = jnp.asarray(pts, jnp.float32)
    steps = (0.0, 0.5, 1.0, 3.0)
    out = complete_batch(ed_params, g_params, pts, model_cfg=m, gan_cfg=gan_cfg, fit_steps=steps)

    x = encode(ed_params, m, pts)
    gx = generate(g_params, gan_cfg, x)
    for b in range(len(pts)):
        dense = [np.asarray(decode(ed_params, m, x + t * (gx - x))[1][b]) for t in steps]
        fits = [cKDTree(d).query(np.asarray(pts[b]))[0].mean() for d in dense]
        best = int(np.argmin(fits))
        assert float(out["step"][b]) == steps[best]
        np.testing.assert_allclose(np.asarray(out["dense"][b]), dense[best], atol=1e-5)
    assert out["dense"].shape == (4, m.n_dense, 3) and out["gfv"].shape == x.shape


def test_a_single_full_step_is_g_itself(tiny_weights):
    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    pts = jnp.asarray(
        np.random.default_rng(2).uniform(-0.4, 0.4, (2, ed_cfg.data.n_input, 3)), jnp.float32
    )
    kw = dict(model_cfg=ed_cfg.model, gan_cfg=gan_cfg)
    plain = complete_batch(ed_params, g_params, pts, **kw)
    fit = complete_batch(ed_params, g_params, pts, fit_steps=(1.0,), **kw)
    np.testing.assert_allclose(np.asarray(fit["dense"]), np.asarray(plain["dense"]), atol=1e-6)


def test_completer_fit_scan_and_its_refusal_without_g(tiny_weights):
    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    cloud = np.random.default_rng(3).uniform(1.0, 2.0, (300, 3)).astype(np.float32)
    dpcg = Completer(ed_params, ed_cfg, g_params, gan_cfg, batch_size=2)
    out = dpcg.complete(cloud, fit_scan=True)
    assert out.shape == (ed_cfg.model.n_dense, 3) and out.dtype == np.float32
    assert len(FIT_STEPS) > 1 and 1.0 in FIT_STEPS
    ned = Completer(ed_params, ed_cfg, model="ned")
    with pytest.raises(ValueError, match="no G"):
        ned.complete(cloud, fit_scan=True)
