"""The scoring protocol against exact references, the batched inference and the masking inputs."""

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcgjax.completion import map_batches
from dpcgjax.data.partials import mask_partial, viewpoint_crop
from dpcgjax.data.synthetic import CATEGORIES
from dpcgjax.evaluation import EvalConfig, emd_points, emd_protocol, evaluate, masked_inputs
from tests.helpers import lsa_emd

N_INPUT = 48


def template(k: int) -> np.ndarray:
    return np.random.default_rng(99).uniform(-0.4, 0.4, (k, 3)).astype(np.float32)


def make_predict(k: int, calls: list | None = None):
    """A deterministic model: a fixed [k, 3] cloud shifted by the input's coordinate-wise max,
    which no resampling order changes (so the expected output is known per item)."""
    base = template(k)

    def predict(points):
        if calls is not None:
            calls.append(points.shape)
        return base[None] + points.max(axis=1, keepdims=True)

    return predict


def items(n_items: int, n_gt: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    partials = [rng.uniform(-0.3, 0.3, (N_INPUT, 3)).astype(np.float32) for _ in range(n_items)]
    completes = rng.uniform(-0.5, 0.5, (n_items, n_gt, 3)).astype(np.float32)
    labels = np.array([0, 2, 2, 5, 0, 2, 5][:n_items])
    return partials, completes, labels


def flat(result: dict) -> dict:
    """An `evaluate` result as {(category or "mean", score): value}."""
    out = {("mean", k): v for k, v in result.items() if k != "per_category"}
    out.update({(c, k): v for c, d in result["per_category"].items() for k, v in d.items()})
    return out


def chamfer_paper(a, b):
    return cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()


def test_evaluate_matches_exact_references_per_category():
    k = 64
    partials, completes, labels = items(7, k)
    predict = make_predict(k)
    got = evaluate(
        predict,
        partials,
        completes,
        labels,
        EvalConfig(n_input=N_INPUT, eval_points=None, batch_size=3),
    )
    dense = [template(k) + p.max(0) for p in partials]
    emd = np.array([10 * lsa_emd(d, g) for d, g in zip(dense, completes)])
    cd = np.array([1e3 * chamfer_paper(d, g) for d, g in zip(dense, completes)])
    for c in np.unique(labels):
        name = CATEGORIES[c]
        sel = labels == c
        assert got["per_category"][name]["n"] == sel.sum()
        assert got["per_category"][name]["emd_x10"] == pytest.approx(emd[sel].mean(), rel=1e-5)
        assert got["per_category"][name]["cd_paper_x1e3"] == pytest.approx(cd[sel].mean(), rel=1e-5)
        assert got["per_category"][name]["cd_l1_x1e3"] == pytest.approx(
            cd[sel].mean() / 2, rel=1e-5
        )
    assert list(got["per_category"]) == [CATEGORIES[c] for c in (0, 2, 5)]  # CATEGORIES order
    means = [emd[labels == c].mean() for c in (0, 2, 5)]
    assert got["emd_x10"] == pytest.approx(np.mean(means), rel=1e-5)  # a mean of category means
    assert got["emd_x10"] != pytest.approx(emd.mean(), rel=1e-3)


def test_evaluate_with_eval_points_above_the_output_size():
    """2048-point subsets of a 64-point completion and its 200-point ground truth: EMD runs on
    64 points of each, as asking for 64 does (this used to raise on unequal sizes)."""
    partials, completes, labels = items(5, 200)
    predict = make_predict(64)
    cfg = EvalConfig(n_input=N_INPUT, eval_points=2048, batch_size=4, seed=1)
    got = evaluate(predict, partials, completes, labels, cfg)
    want = evaluate(
        predict,
        partials,
        completes,
        labels,
        EvalConfig(n_input=N_INPUT, eval_points=64, batch_size=4, seed=1),
    )
    assert got == want
    assert emd_points(2048, 64, 200) == 64 and emd_points(None, 300, 200) == 200
    assert emd_points(32, 64, 200) == 32
    # what the tables record: exact LSA up to the default exact_max, the sparse bound above
    assert emd_protocol(1024) == {"points": 1024, "solver": "exact"}
    assert emd_protocol(4096)["solver"] == emd_protocol(None)["solver"] == "sparse"


def test_evaluate_batches_pad_to_one_shape():
    k = 32
    partials, completes, labels = items(7, k)
    calls = []
    a = evaluate(
        make_predict(k, calls),
        partials,
        completes,
        labels,
        EvalConfig(n_input=N_INPUT, eval_points=None, batch_size=3),
    )
    assert calls == [(3, N_INPUT, 3)] * 3  # 7 items: 3 + 3 + 1 padded to 3
    b = evaluate(
        make_predict(k),
        partials,
        completes,
        labels,
        EvalConfig(n_input=N_INPUT, eval_points=None, batch_size=8),
    )
    assert flat(a) == pytest.approx(
        flat(b), rel=1e-6
    )  # without subsets the batch size changes nothing


def test_map_batches_pads_drops_padding_and_compiles_once():
    traces = []

    @jax.jit
    def fn(x):
        traces.append(x.shape)  # runs once per trace, i.e. per compile
        return x * 2.0 + 1.0

    inputs = np.arange(7 * 2, dtype=np.float32).reshape(7, 2)
    out = map_batches(fn, inputs, 3)
    np.testing.assert_array_equal(out, inputs * 2 + 1)
    assert traces == [(3, 2)]
    np.testing.assert_array_equal(map_batches(fn, inputs[:2], 3), inputs[:2] * 2 + 1)
    assert traces == [(3, 2)]  # a short last batch is padded, not recompiled


@pytest.mark.parametrize("bad", [0, -1, 2.5])
def test_map_batches_rejects_bad_batch_size(bad):
    with pytest.raises(ValueError, match="batch_size"):
        map_batches(lambda x: x, np.zeros((3, 2)), bad)


def test_map_batches_rejects_no_inputs():
    with pytest.raises(ValueError, match="no inputs"):
        map_batches(lambda x: x, np.zeros((0, 2)), 4)


@pytest.mark.parametrize("ratio", [0.29, 0.57, 0.58, 0.8])
def test_masked_inputs_seed_each_ratio_by_its_rounded_percentage(ratio):
    """0.29 * 100 is 28.999...: truncating would seed it like 0.28."""
    completes = np.random.default_rng(3).uniform(-0.5, 0.5, (3, 500, 3))
    rng = np.random.default_rng([4, round(ratio * 100)])
    want = [mask_partial(c, ratio, rng) for c in completes]
    got = masked_inputs(completes, ratio, seed=4)
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
    rng = np.random.default_rng([4, round(ratio * 100)])
    crops = masked_inputs(completes, ratio, seed=4, method="viewpoint")
    assert all(np.array_equal(a, viewpoint_crop(c, ratio, rng)) for a, c in zip(crops, completes))
    assert len(got[0]) == 500 - round(ratio * 500)


def test_masked_inputs_rejects_unknown_method():
    with pytest.raises(ValueError, match="method"):
        masked_inputs(np.zeros((1, 10, 3)), 0.5, method="random")
