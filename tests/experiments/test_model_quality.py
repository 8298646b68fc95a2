"""model_quality.score against a KD-tree CD-L1 and F-score, and exact assignment EMD."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from experiments.model_quality import paired_difference, paired_lines, score


def test_score_matches_independent_references():
    rng = np.random.default_rng(0)
    preds = [rng.uniform(-0.4, 0.4, (300, 3)).astype(np.float32) for _ in range(2)]
    gts = [rng.uniform(-0.4, 0.4, (300, 3)).astype(np.float32) for _ in range(2)]
    out = score(preds, gts, labels=[0, 0], eval_points=300)  # one category: its mean is the mean
    cd, fs, em = [], [], []
    for p, g in zip(preds, gts):
        d1, d2 = cKDTree(g).query(p)[0], cKDTree(p).query(g)[0]
        cd.append((d1.mean() + d2.mean()) / 2 * 1e3)
        prec, rec = (d1 < 0.01).mean(), (d2 < 0.01).mean()
        fs.append(0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec))
        c = cdist(p.astype(np.float64), g.astype(np.float64))
        r, k = linear_sum_assignment(c)
        em.append(c[r, k].mean() * 10)
    assert out["cd_l1_x1e3"]["mean"] == pytest.approx(np.mean(cd), rel=1e-4)
    assert out["fscore"]["mean"] == pytest.approx(np.mean(fs), abs=1e-6)
    assert out["emd_x10"]["mean"] == pytest.approx(np.mean(em), rel=1e-4)
    assert out["cd_l1_x1e3"]["per_shape"] == pytest.approx(cd, rel=1e-4)
    assert out["emd_x10"]["per_shape"] == pytest.approx(em, rel=1e-4)


def test_a_paired_difference_is_the_mean_gap_and_its_standard_error():
    a, b = [10.0, 12.0, 14.0, 16.0], [9.0, 12.5, 13.0, 15.5]  # gaps -1, 0.5, -1, -0.5
    mean, se = paired_difference(a, b)
    assert mean == pytest.approx(-0.5)
    # sample variance of the gaps: (0.25 + 1 + 0.25 + 0) / 3 = 0.5, over 4 shapes
    assert se == pytest.approx(np.sqrt(0.5 / 4))
    with pytest.raises(ValueError, match="at least 2 shapes"):
        paired_difference([1.0], [2.0])
    row = lambda v: {"cd_l1_x1e3": {"per_shape": v}}
    table = {"input as it is": row([0.0] * 4), "old": row(a), "new": row(b)}
    assert paired_lines(table) == ["- new - old: CD-L1 x1e3 -0.50 (standard error 0.35)"]


def test_figure_only_draws_the_real_scans_and_scores_nothing(tmp_path, monkeypatch):
    from dpcgjax import viz
    from dpcgjax.io import read_points
    from experiments import model_quality

    drawn = {}
    plot = viz.plot_clouds

    def spy(rows, titles, path):
        drawn.update(rows=rows, titles=titles)
        plot(rows, titles, path)

    monkeypatch.setattr(viz, "plot_clouds", spy)
    fig, out = tmp_path / "scans.png", tmp_path / "mq"
    model_quality.main(
        ["--weights", "cpu", "--figure", str(fig), "--figure-only", "--figure-keep-input"]
        + ["--out", str(out)]
    )
    assert fig.stat().st_size > 10_000 and not out.exists()
    scans = sorted(model_quality.DEMO.glob("*.pcd"))
    assert len(drawn["rows"]) == len(scans)
    assert drawn["titles"][0][:3] == [
        f"{scans[0].stem} scan ({len(read_points(scans[0]))} pts), front",
        "cpu, front",
        "cpu + input kept, front",
    ]
    # the kept column holds every scan point (in the figure's frame); the plain one does not
    for row in drawn["rows"]:
        scan, plain, kept = (np.asarray(a, np.float64) for a in row[:3])
        assert cKDTree(kept).query(scan)[0].max() < 1e-5
        assert cKDTree(plain).query(scan)[0].max() > 1e-3


def test_missing_weights_are_a_one_line_error_before_the_test_split_is_read(
    tmp_path, capsys, monkeypatch
):
    from experiments import model_quality

    read = lambda *a, **k: pytest.fail("the test split was read before the weights")
    monkeypatch.setattr(model_quality, "test_inputs", read)
    missing, out = tmp_path / "no-such-weights.npz", tmp_path / "mq"
    with pytest.raises(SystemExit) as e:
        model_quality.main(["--weights", str(missing), "--out", str(out), "--figure", ""])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith("error: no checkpoint at ") and str(missing) in err
    assert not out.exists()
