"""Resampling and the fixed-shape batch iterator, over a packed fake PCN tree."""

import numpy as np
import pytest

from dpcgjax.data import pcn
from dpcgjax.data.pipeline import batch_iterator, pad_with_mask, resample, steps_per_epoch
from tests.data.test_pcn import G, make_tree


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    root = tmp_path_factory.mktemp("pcn")
    make_tree(root, n_train=(2, 2))  # 4 models x 8 views = 32 views
    return pcn.load_packed(root, "train", progress=False)


def test_resample_properties():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)).astype(np.float32)
    down = resample(pts, 60, np.random.default_rng(1))
    assert down.shape == (60, 3) and down.dtype == np.float32
    assert len(np.unique(down, axis=0)) == 60  # no duplicates when K >= n
    assert np.isin(down.view("V12"), pts.view("V12")).all()
    up = resample(pts, 250, np.random.default_rng(1))
    assert up.shape == (250, 3)
    # PCN's order: all K points first (a permutation), then n - K random repeats.
    assert sorted(map(tuple, up[:100])) == sorted(map(tuple, pts))
    assert np.isin(up[100:].view("V12"), pts.view("V12")).all()
    np.testing.assert_array_equal(up, resample(pts, 250, np.random.default_rng(1)))
    assert not np.array_equal(up, resample(pts, 250, np.random.default_rng(2)))
    with pytest.raises(ValueError, match="zero points"):
        resample(np.zeros((0, 3)), 10, rng)
    with pytest.raises(ValueError, match=r"shape \[K, 3\]"):
        resample(np.zeros((5, 2)), 10, rng)


def test_pad_with_mask():
    pts = np.arange(15, dtype=np.float32).reshape(5, 3)
    padded, mask = pad_with_mask(pts, 8)
    assert padded.shape == (8, 3) and mask.tolist() == [True] * 5 + [False] * 3
    np.testing.assert_array_equal(padded[:5], pts)
    np.testing.assert_array_equal(padded[5:], np.repeat(pts[:1], 3, axis=0))
    with pytest.raises(ValueError, match="more than n=4"):
        pad_with_mask(pts, 4)


def test_batches_have_fixed_shapes_and_cover_all_views(packed):
    assert (
        len(packed) == 32
        and steps_per_epoch(packed, 5) == 6
        and steps_per_epoch(packed, 5, False) == 7
    )
    batches = list(batch_iterator(packed, 5, 64, seed=0, epoch=0))
    assert len(batches) == 6
    for b in batches:
        assert b["partial"].shape == (5, 64, 3) and b["partial"].dtype == np.float32
        assert b["complete"].shape == (5, G, 3) and b["complete"].dtype == np.float32
        assert b["label"].dtype == np.int32 and b["index"].dtype == np.int32 and b["valid"].all()
        for i, idx in enumerate(b["index"]):
            m = packed.partial_model[idx]
            np.testing.assert_array_equal(b["complete"][i], packed.complete[m])
            assert b["label"][i] == packed.labels[m]
            assert np.isin(b["partial"][i].view("V12"), packed.partial(idx).view("V12")).all()
    seen = np.concatenate([b["index"] for b in batches])
    assert len(set(seen.tolist())) == 30  # no repeats; 2 dropped by drop_last
    # Without drop_last every view appears exactly once among the valid entries.
    full = list(batch_iterator(packed, 5, 64, seed=0, epoch=0, drop_last=False))
    assert len(full) == 7 and all(b["partial"].shape == (5, 64, 3) for b in full)
    valid = np.concatenate([b["index"][b["valid"]] for b in full])
    assert sorted(valid.tolist()) == list(range(32))
    # Every view of every model, so all 8 views per model are drawn.
    views = {(int(packed.partial_model[i]), int(packed.partial_view[i])) for i in valid}
    assert views == {(m, v) for m in range(4) for v in range(8)}


def test_batches_are_deterministic_and_reshuffled_per_epoch(packed):
    def run(**kw):
        return list(batch_iterator(packed, 4, 32, n_gt=128, **kw))

    a, b = run(seed=3, epoch=1), run(seed=3, epoch=1, prefetch=0)
    for x, y in zip(a, b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    order = lambda bs: np.concatenate([x["index"] for x in bs]).tolist()
    assert order(a) != order(run(seed=3, epoch=2)) and order(a) != order(run(seed=4, epoch=1))
    assert order(run(seed=0, epoch=0, shuffle=False)) == list(range(32))
    # start= resumes mid-epoch with exactly the batches an uninterrupted epoch gives.
    for x, y in zip(run(seed=3, epoch=1, start=5), a[5:], strict=True):
        np.testing.assert_array_equal(x["partial"], y["partial"])


def test_n_gt_draws_a_subset_of_the_ground_truth(packed):
    (b, *_) = batch_iterator(packed, 4, 32, seed=0, epoch=0, n_gt=100)
    assert b["complete"].shape == (4, 100, 3)
    for i, idx in enumerate(b["index"]):
        gt = packed.complete[packed.partial_model[idx]]
        sub = b["complete"][i]
        assert len(np.unique(sub, axis=0)) == 100 and np.isin(sub.view("V12"), gt.view("V12")).all()


def test_early_stop_and_errors(packed):
    it = batch_iterator(packed, 4, 32, seed=0, epoch=0)
    next(it)
    it.close()  # stops the prefetch thread without hanging
    with pytest.raises(ValueError, match="fewer than batch_size=64"):
        next(batch_iterator(packed, 64, 32, seed=0, epoch=0))
    with pytest.raises(ValueError, match=r"n_gt=99999 must lie in \[1, 16384\]"):
        next(batch_iterator(packed, 4, 32, seed=0, epoch=0, n_gt=99999))
    with pytest.raises(ValueError, match="non-negative"):
        next(batch_iterator(packed, 4, 32, seed=-1, epoch=0))


def test_prefetch_thread_errors_reach_the_consumer():
    from dpcgjax.data.pipeline import _prefetched

    def produce(i):
        if i == 2:
            raise RuntimeError("bad batch 2")
        return i

    got = []
    with pytest.raises(RuntimeError, match="bad batch 2"):
        for x in _prefetched(produce, range(5), 2):
            got.append(x)
    assert got == [0, 1]
