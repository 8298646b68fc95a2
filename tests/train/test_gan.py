"""GAN pipeline: one compiled step for the 5:1 loop, stability on real features, resume."""

import dataclasses

import jax
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax import runs
from dpcgjax.completion import encode
from dpcgjax.data.pcn import load_packed
from dpcgjax.models.autoencoder import AutoEncoder
from dpcgjax.train import ed, gan, loop


def _tiny_gan(**kw) -> C.GANConfig:
    _, cfg = C.preset("tiny")
    return dataclasses.replace(cfg, **kw)


def _features(tiny_ed_run):
    params, ed_cfg = ed.load_ed(tiny_ed_run)
    train = load_packed(ed_cfg.data.root, "train")
    x, y = gan.features(params, ed_cfg.model, train, ed_cfg.data.n_input, seed=0)
    return x, y[train.partial_model]


def test_step_compiles_once_and_stays_stable(tiny_ed_run):
    """A few hundred steps on cached real features: finite losses, L1(G(x), y) falls."""
    x, y = _features(tiny_ed_run)
    cfg = _tiny_gan()
    state = gan.create_gan_state(cfg, x.shape[1], jax.random.key(0))
    step = gan.make_gan_step(cfg)
    batches = gan.gan_batches(x, y, cfg, 0)
    history = []
    with loop.count_compilations() as names:
        for _ in range(300):
            state, m = step(state, next(batches))
            history.append(jax.device_get(m))
    assert len([n for n in names if "gan_step" in n]) == 1
    for key in ("loss_d", "loss_g", "g_adv", "g_feat"):
        assert np.isfinite([h[key] for h in history]).all(), key
    l1 = [h["l1_gx_y"] for h in history]
    assert np.mean(l1[-20:]) < 0.5 * np.mean(l1[:5])
    assert int(state.step) == 300


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory, tiny_ed_run):
    """A tiny GAN run trained in one call: (workdir, summary)."""
    workdir = tmp_path_factory.mktemp("gan-straight")
    return workdir, gan.train_and_evaluate(_tiny_gan(), workdir, tiny_ed_run)


def _same_generator(a, b):
    ga, _ = runs.load_gan(a, 128, which="latest")
    gb, _ = runs.load_gan(b, 128, which="latest")
    for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_train_and_evaluate_and_resume(tmp_path, tiny_ed_run, straight_run):
    cfg = _tiny_gan()
    workdir, straight = straight_run
    assert {"depth", "mask80"} <= set(straight) and "stopped" not in straight
    for name in ("ned", "dpcg"):
        assert np.isfinite(straight["mask80"][name]["emd_x10"])
    assert (workdir / "curves.png").exists()

    gan.train_and_evaluate(dataclasses.replace(cfg, epochs=1), tmp_path / "b", tiny_ed_run)
    gan.train_and_evaluate(cfg, tmp_path / "b", tiny_ed_run)
    _same_generator(workdir, tmp_path / "b")
    assert straight["step"] > 1


def test_time_limit_ends_a_run_that_the_next_call_finishes(tmp_path, tiny_ed_run, straight_run):
    """A spent time limit stops after one step, evaluated and saved; the next call goes on to
    the generator of one straight run."""
    workdir, straight = straight_run
    first = gan.train_and_evaluate(_tiny_gan(), tmp_path, tiny_ed_run, time_limit_s=0.0)
    assert first["step"] == 1 < straight["step"] and first["stopped"].endswith("at step 1")
    rows = loop.read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in rows if r["split"] == "val"] == [1]
    last = gan.train_and_evaluate(_tiny_gan(), tmp_path, tiny_ed_run)
    assert last["step"] == straight["step"] and "stopped" not in last
    _same_generator(tmp_path, workdir)


def test_encode_all_batches_match_one_call():
    """The frozen encoder's features do not depend on the batching (the last batch padded)."""
    ed_cfg, _ = C.preset("tiny")
    clouds = np.random.default_rng(0).normal(size=(6, ed_cfg.data.n_input, 3)).astype(np.float32)
    params = AutoEncoder(ed_cfg.model).init(jax.random.key(0), clouds[:1])["params"]
    batched = gan._encode_all(params, ed_cfg.model, clouds, 4, "encode")
    whole = np.asarray(encode(params, ed_cfg.model, clouds))
    assert batched.shape == whole.shape == (6, ed_cfg.model.gfv_dim)
    np.testing.assert_allclose(batched, whole, rtol=1e-5, atol=1e-6)


def test_masked_pairs_replace_a_share_of_the_views_by_their_masked_truth(tiny_ed_run):
    """mask_frac swaps about that share of the training partials for points of their own
    model's truth, with the rest (and their resampling) left as they were."""
    _, ed_cfg = ed.load_ed(tiny_ed_run)
    train = load_packed(ed_cfg.data.root, "train")
    views = np.arange(len(train))
    rng = np.random.default_rng(0)
    n = ed_cfg.data.n_input
    depth = np.stack([gan.resample(train.partial(v), n, rng) for v in views]).astype(np.float32)
    out = gan.masked_partials(train, views, depth, 0.5, (0.8, 0.8), seed=0)
    changed = np.flatnonzero(np.any(out != depth, axis=(1, 2)))
    assert 0.2 * len(views) < len(changed) < 0.8 * len(views)
    for i in changed:
        truth = train.complete[train.partial_model[i]]
        d = np.linalg.norm(out[i][:, None] - truth[None], axis=-1).min(axis=1)
        assert d.max() < 1e-6  # points of its own model's truth
    assert gan.masked_partials(train, views, depth, 0.0, (0.8, 0.8), seed=0) is not depth
    np.testing.assert_array_equal(
        gan.masked_partials(train, views, depth, 0.0, (0.8, 0.8), 0), depth
    )
    with pytest.raises(ValueError, match="mask_frac"):
        _tiny_gan(mask_frac=-0.1)


def test_coarse_term_is_the_chamfer_of_the_decoded_coarse_cloud_and_pulls_g_toward_the_truth():
    """coarse_weight adds CD-L1(coarse(G(x)), truth) to G's loss: the step reports it equal to a
    KD-tree chamfer of the frozen decoder's coarse cloud, and a few hundred steps of that term
    alone (eq. 6's terms off) bring the coarse clouds nearer their truths."""
    from scipy.spatial import cKDTree

    from dpcgjax.completion import decode_coarse

    ed_cfg, _ = C.preset("tiny")
    model = ed_cfg.model
    rng = np.random.default_rng(0)
    clouds = rng.normal(size=(8, ed_cfg.data.n_input, 3)).astype(np.float32)
    params = AutoEncoder(model).init(jax.random.key(0), clouds[:1])["params"]
    x = np.asarray(encode(params, model, clouds))
    truths = (rng.normal(size=(4, 64, 3)).astype(np.float32), np.arange(8) % 4)
    cfg = _tiny_gan(coarse_weight=1.0, adv_weight=0.0, feat_weight=0.0, d_steps=1, residual=True)
    coarse_fn = lambda g: decode_coarse(params, model, g)
    with pytest.raises(ValueError, match="coarse_fn"):
        gan.make_gan_step(cfg)
    step = gan.make_gan_step(cfg, coarse_fn)
    state = gan.create_gan_state(cfg, x.shape[1], jax.random.key(1))
    batch = next(gan.gan_batches(x, x, cfg, 0, truths))
    assert batch["truth"].shape == (1, cfg.batch_size, 64, 3)

    def reference(gx, truth):  # mean over the batch of (mean a->b + mean b->a) / 2
        coarse = np.asarray(coarse_fn(gx))
        return np.mean(
            [
                (cKDTree(t).query(c)[0].mean() + cKDTree(c).query(t)[0].mean()) / 2
                for c, t in zip(coarse, truth)
            ]
        )

    gx0 = state.g.apply_fn({"params": state.g.params}, batch["x"][-1])
    np.testing.assert_array_equal(np.asarray(gx0), batch["x"][-1])  # residual: G starts as x
    state, m = step(state, batch)
    np.testing.assert_allclose(float(m["g_coarse"]), reference(gx0, batch["truth"][-1]), rtol=1e-4)
    first = float(m["g_coarse"])
    batches = gan.gan_batches(x, x, cfg, 1, truths)
    for _ in range(200):
        state, m = step(state, next(batches))
    assert float(m["g_coarse"]) < 0.8 * first
    with pytest.raises(ValueError, match="coarse_weight"):
        _tiny_gan(coarse_weight=-1.0)
