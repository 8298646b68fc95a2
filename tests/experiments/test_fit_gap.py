"""experiments.fit_gap against brute-force references: the retrieval pick and its distance
(all pairwise distances), the oracle's pick (a KD-tree CD-L1 of every candidate), the stratified
standard error (scipy's per-category SEM) and the scores of the picked shapes."""

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from experiments import fit_gap

G = 256  # points per shape: small, so the exact EMD is quick


def _cd_l1_x1e3(a, b):
    return (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2 * 1e3


def _ellipsoids(n, rng):
    """n noisy ellipsoid surfaces [n, G, 3] of random axes."""
    d = rng.normal(size=(n, G, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    return (d * rng.uniform(0.1, 0.4, (n, 1, 3))).astype(np.float32)


@pytest.fixture(scope="module")
def bank():
    """12 training shapes in two categories (0 and 2)."""
    ids = np.array([f"m{i}" for i in range(12)])
    return _ellipsoids(12, np.random.default_rng(1)), np.repeat([0, 2], 6), ids


@pytest.fixture(scope="module")
def test_set():
    """4 new shapes, two of each category; a partial is the part of its shape with x > 0 (of
    varying size)."""
    truths = _ellipsoids(4, np.random.default_rng(2))
    return [t[t[:, 0] > 0] for t in truths], truths, np.array([0, 0, 2, 2])


def _brute_nearest(partial, shapes, labels, label, k):
    pool = np.flatnonzero(labels == label)
    d = np.array([cdist(partial, shapes[j]).min(1).mean() for j in pool])
    order = np.argsort(d)[:k]
    return pool[order], d[order]


def test_nearest_shapes_match_brute_force_within_the_category(bank, test_set):
    shapes, labels, _ = bank
    partials, _, test_labels = test_set
    idx, dist = fit_gap.nearest_shapes(partials, test_labels, shapes, labels, k=4)
    assert idx.shape == dist.shape == (4, 4)
    for i, p in enumerate(partials):
        ref_idx, ref_d = _brute_nearest(p, shapes, labels, test_labels[i], 4)
        np.testing.assert_array_equal(idx[i], ref_idx)
        np.testing.assert_allclose(dist[i], ref_d, rtol=1e-6)
        assert (labels[idx[i]] == test_labels[i]).all()
    with pytest.raises(ValueError, match="fewer than k=7"):
        fit_gap.nearest_shapes(partials, test_labels, shapes, labels, k=7)


def test_oracle_picks_the_candidate_nearest_the_truth(bank, test_set):
    shapes, labels, _ = bank
    _, truths, test_labels = test_set
    rng = np.random.default_rng(3)
    cands = np.stack(
        [rng.choice(np.flatnonzero(labels == c), 4, replace=False) for c in test_labels]
    )
    picks = fit_gap.oracle_pick(cands, shapes, truths)
    for i, cand in enumerate(cands):
        cd = [_cd_l1_x1e3(shapes[j].astype(np.float64), truths[i].astype(np.float64)) for j in cand]
        assert picks[i] == cand[int(np.argmin(cd))]


def test_category_mean_se_is_the_stratified_sem():
    rng = np.random.default_rng(4)
    values = rng.normal(size=30)
    labels = np.repeat([0, 3, 5], [8, 10, 12])
    mean, se = fit_gap.category_mean_se(values, labels)
    groups = [values[labels == c] for c in (0, 3, 5)]
    assert mean == pytest.approx(np.mean([g.mean() for g in groups]))
    assert se == pytest.approx(np.sqrt(sum(stats.sem(g) ** 2 for g in groups)) / 3)
    assert fit_gap.category_mean_se([1.0, 2.0, 3.0], [0, 0, 1])[1] is None  # one shape: no SE


def _fit_gap_on(bank, test_set, **kw) -> dict:
    """fit_gap on the depth test set, with the partial itself, repeated up to G points, as the
    model's completion (a model to compare to)."""
    return fit_gap.fit_gap(
        lambda clouds: [np.resize(c, (G, 3)) for c in clouds],
        {"depth": test_set},
        test_set,
        bank,
        k=3,
        eval_points=64,
        emd_per_category=1,
        log=lambda _: None,
        **kw,
    )


def test_fit_gap_scores_the_picked_shapes(bank, test_set):
    shapes, labels, ids = bank
    partials, truths, test_labels = test_set
    res = _fit_gap_on(bank, test_set)
    np.testing.assert_array_equal(fit_gap.emd_items(test_labels, 1), [0, 2])
    rows = res["inputs"]["depth"]
    model_cd = [_cd_l1_x1e3(np.resize(p, (G, 3)), t) for p, t in zip(partials, truths)]
    np.testing.assert_allclose(rows["model"]["cd_l1_x1e3"]["per_shape"], model_cd, rtol=1e-4)
    retrieval_cd, oracle_cd = [], []
    for i, p in enumerate(partials):
        near, _ = _brute_nearest(p, shapes, labels, test_labels[i], 3)
        assert res["picks"]["depth"]["retrieval"][i] == ids[near[0]]
        cds = [_cd_l1_x1e3(shapes[j], truths[i]) for j in near]
        assert res["picks"]["depth"]["oracle"][i] == ids[near[int(np.argmin(cds))]]
        retrieval_cd.append(cds[0])
        oracle_cd.append(min(cds))
    assert any(o < r for o, r in zip(oracle_cd, retrieval_cd))  # the two rows differ here
    np.testing.assert_allclose(
        rows["retrieval"]["cd_l1_x1e3"]["per_shape"], retrieval_cd, rtol=1e-4
    )
    np.testing.assert_allclose(rows["oracle"]["cd_l1_x1e3"]["per_shape"], oracle_cd, rtol=1e-4)
    assert len(rows["oracle"]["emd_x10"]["per_shape"]) == 2  # the first shape of each category
    diff = rows["retrieval"]["vs_model"]["cd_l1_x1e3"]["diff"]
    assert diff == pytest.approx(np.mean(retrieval_cd) - np.mean(model_cd), rel=1e-4)
    assert res["train"]["cd_l1_x1e3"]["mean"] == pytest.approx(rows["model"]["cd_l1_x1e3"]["mean"])
    table = fit_gap.tables(res, "m", 3)["depth (4 test shapes)"]
    assert f"{rows['oracle']['cd_l1_x1e3']['mean']:.2f} ± " in table and "(unpaired)" in table


def test_keep_input_keeps_the_scan_in_retrieval_and_the_oracle(bank, test_set):
    """With keep_input the retrieved shape is scored with the scan's points in it, exactly as
    `keep_observed` (the Completer's keep_input) puts them there."""
    from dpcgjax.completion import keep_observed

    shapes, labels, _ = bank
    partials, truths, test_labels = test_set
    res = _fit_gap_on(bank, test_set, keep_input=True)
    for i, p in enumerate(partials):
        near, _ = _brute_nearest(p, shapes, labels, test_labels[i], 3)
        kept = keep_observed(shapes[near[0]], p, np.random.default_rng(0))
        scan_rows = {tuple(r) for r in p.tolist()}
        assert sum(tuple(r) in scan_rows for r in kept.tolist()) == min(len(p), G // 2)
        assert res["inputs"]["depth"]["retrieval"]["cd_l1_x1e3"]["per_shape"][i] == pytest.approx(
            _cd_l1_x1e3(kept, truths[i]), rel=1e-4
        )
    table = fit_gap.tables(res, "m", 3, ", scan kept")["depth (4 test shapes)"]
    assert "retrieval: nearest training shape, scan kept" in table


def test_the_ceiling_row_scores_the_reproduced_truths_once(bank, test_set):
    """The ceiling row scores what `reproduce` makes of each truth, against that truth, and
    two inputs with the same truths share one call."""
    partials, truths, test_labels = test_set
    calls = []

    def reproduce(clouds):
        calls.append(len(clouds))
        return [c + np.float32(0.01) for c in clouds]  # a decoder that shifts every point

    res = fit_gap.fit_gap(
        lambda clouds: [np.resize(c, (G, 3)) for c in clouds],
        {"depth": test_set, "again": test_set},
        test_set,
        bank,
        k=3,
        eval_points=64,
        emd_per_category=1,
        reproduce=reproduce,
        log=lambda _: None,
    )
    assert calls == [len(truths)]
    want = [_cd_l1_x1e3(t + np.float32(0.01), t) for t in truths]
    for name in ("depth", "again"):
        row = res["inputs"][name]["ceiling"]
        np.testing.assert_allclose(row["cd_l1_x1e3"]["per_shape"], want, rtol=1e-4)
        assert row["vs_model"]["cd_l1_x1e3"]["diff"] < 0  # nearer than the repeated partial
    table = fit_gap.tables(res, "m", 3)["depth (4 test shapes)"]
    assert "ceiling: the encoder-decoder given the complete truth" in table
    assert "ceiling" not in _fit_gap_on(bank, test_set)["inputs"]["depth"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--weights", "no-such-weights"], "no checkpoint at no-such-weights"),
        (["--inputs", "depth,kitti"], "--inputs takes a comma-separated subset"),
        (["--k", "0"], "--k must be at least 1"),
    ],
)
def test_bad_arguments_give_a_one_line_error(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        fit_gap.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and "Traceback" not in "".join(err)


def test_missing_weights_are_one_line_without_the_usage(tmp_path, capsys):
    missing = tmp_path / "no-such-weights.npz"
    with pytest.raises(SystemExit) as e:
        fit_gap.main(["--weights", str(missing), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"error: no checkpoint at {missing}")
    assert not (tmp_path / "fit_gap").exists()
