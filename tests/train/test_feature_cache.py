"""The GAN's feature cache: read back only for the same encoder and the same input clouds."""

import os

import jax
import numpy as np

from dpcgjax.data.pcn import load_packed
from dpcgjax.train import ed, feature_cache, gan


def _counting_encoder(monkeypatch):
    calls = []
    real = gan._encode_all

    def counted(*args, **kw):
        calls.append(args[-1])
        return real(*args, **kw)

    monkeypatch.setattr(gan, "_encode_all", counted)
    return calls


def test_resume_reads_the_features_back(tmp_path, monkeypatch, tiny_ed_run):
    params, ed_cfg = ed.load_ed(tiny_ed_run)
    train = load_packed(ed_cfg.data.root, "train")
    n = ed_cfg.data.n_input
    x0, y0 = gan.features(params, ed_cfg.model, train, n, seed=0)
    calls = _counting_encoder(monkeypatch)

    x1, y1 = gan.features(params, ed_cfg.model, train, n, seed=0, cache=tmp_path)
    assert len(calls) == 2 and (tmp_path / feature_cache.FILE).exists()
    x2, y2 = gan.features(params, ed_cfg.model, train, n, seed=0, cache=tmp_path)
    assert len(calls) == 2  # read back, not encoded
    for a in (x1, x2):
        np.testing.assert_array_equal(a, x0)
    for b in (y1, y2):
        np.testing.assert_array_equal(b, y0)

    # Another seed resamples other input clouds; other encoder weights are another encoder.
    gan.features(params, ed_cfg.model, train, n, seed=1, cache=tmp_path)
    assert len(calls) == 4
    other = jax.tree.map(lambda a: a * 1.01, params)
    x3, _ = gan.features(other, ed_cfg.model, train, n, seed=1, cache=tmp_path)
    assert len(calls) == 6 and not np.array_equal(x3, x0)


def test_a_torn_cache_is_recomputed(tmp_path):
    (tmp_path / feature_cache.FILE).write_bytes(b"PK\x03\x04 torn")
    calls = []

    def compute():
        calls.append(1)
        return {"x": np.arange(6.0).reshape(2, 3)}

    arrays, hit = feature_cache.cached(tmp_path, "k", compute)
    assert not hit and calls == [1]
    again, hit = feature_cache.cached(tmp_path, "k", compute)
    assert hit and calls == [1]
    np.testing.assert_array_equal(again["x"], arrays["x"])
    _, hit = feature_cache.cached(tmp_path, "another key", compute)
    assert not hit and calls == [1, 1]


def test_the_key_covers_the_inputs():
    a = {"partials": np.zeros((2, 4, 3), np.float32)}
    b = {"partials": np.zeros((2, 4, 3), np.float32)}
    b["partials"][1, 2, 0] = 1e-7
    k = feature_cache.inputs_key("sha", {"width": 8}, a)
    assert k == feature_cache.inputs_key("sha", {"width": 8}, {"partials": a["partials"].copy()})
    assert k != feature_cache.inputs_key("sha", {"width": 8}, b)
    assert k != feature_cache.inputs_key("sha2", {"width": 8}, a)
    assert k != feature_cache.inputs_key("sha", {"width": 16}, a)


def test_links_planted_at_the_cache_are_replaced_not_written_through(tmp_path):
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious")
    (tmp_path / feature_cache.FILE).symlink_to(victim)
    tmp_name = tmp_path / f".{feature_cache.FILE}.tmp-{os.getpid()}"
    tmp_name.symlink_to(victim)  # the temporary name a write would open
    arrays, hit = feature_cache.cached(tmp_path, "k", lambda: {"x": np.ones(3)})
    assert not hit and victim.read_bytes() == b"precious"
    # The O_NOFOLLOW open refused the planted temporary link: no cache, and a warning only.
    assert (tmp_path / feature_cache.FILE).is_symlink()
    tmp_name.unlink()
    feature_cache.cached(tmp_path, "k", lambda: {"x": np.ones(3)})
    assert victim.read_bytes() == b"precious"
    assert not (tmp_path / feature_cache.FILE).is_symlink()
    again, hit = feature_cache.cached(tmp_path, "k", lambda: {"x": np.zeros(3)})
    assert hit and np.array_equal(again["x"], np.ones(3))
