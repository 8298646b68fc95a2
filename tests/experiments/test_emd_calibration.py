"""The EMD calibration's rows against scipy's exact assignment, its summary and its resume."""

import json

import numpy as np
import pytest

from dpcgjax.api import weights_digest
from experiments import emd_calibration as cal
from tests.helpers import lsa_emd, surface_pair


def test_pair_row_brackets_the_exact_emd_and_scores_seeded_subsets():
    x, y = surface_pair("torus", 600, "far", seed=4)
    row = cal.pair_row(x, y, seed=3, subsets=(128, 256))
    exact = 10.0 * lsa_emd(x, y)
    assert row["full_lower"] <= exact * (1 + 1e-6)
    assert exact <= row["full_upper"] * (1 + 1e-6)
    assert (row["full_upper"] - row["full_lower"]) / row["full_upper"] < 0.01
    rng = np.random.default_rng(3)
    for m in (128, 256):
        i, j = rng.choice(600, m, replace=False), rng.choice(600, m, replace=False)
        assert row[f"sub{m}"] == pytest.approx(10.0 * lsa_emd(x[i], y[j]), rel=1e-5)


def test_summary_ratios_and_rank_correlation():
    rows = [
        {
            "full_lower": 0.9 * v,
            "full_upper": v,
            "sub1024": 1.3 * v,
            "sub2048": 1.1 * v + 0.01,
            "cpu_seconds": 2.0,
        }
        for v in (0.4, 0.5, 0.7, 0.6)
    ]
    s = cal.summarise(rows)
    assert s["n"] == 4 and s["full_upper"] == pytest.approx(0.55)
    assert s["ratio1024"] == pytest.approx(1.3)
    assert s["ratio2048"] == pytest.approx((1.1 * 0.55 + 0.01) / 0.55)
    assert s["spearman1024"] == pytest.approx(1.0) and s["bracket_max"] == pytest.approx(0.1)
    assert "| N-DPC | 4 |" in cal.table({"ned": s}, "w", "depth")


def test_rows_resume_and_refuse_another_run(tmp_path, capsys):
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps({"model": "ned", "item": 0}) + "\n" + '{"model": "ned", "it')
    assert cal.read_rows(path) == [{"model": "ned", "item": 0}]  # a torn last line is dropped
    argv = ["--out", str(tmp_path), "--weights", "cpu-long"]
    key = {"inputs": "depth", "per_category": 8}
    for other in (
        {"weights": "cpu", "weights_sha1": weights_digest("cpu"), **key},
        # same name, another file: the shipped weights were replaced since these rows
        {"weights": "cpu-long", "weights_sha1": weights_digest("cpu"), **key},
    ):
        path.write_text(json.dumps(other) + "\n")
        with pytest.raises(ValueError, match="use another --out"):
            cal.run(cal.build_args(argv))
        with pytest.raises(SystemExit) as e:
            cal.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1, err
        assert err.startswith(f"error: {path} holds rows of ") and "use another --out" in err


def test_rows_go_on_under_another_name_of_the_same_file(tmp_path):
    from dpcgjax.api import resolve_checkpoint

    key = {"inputs": "depth", "per_category": 8, "model": "ned", "item": 0}
    row = {"weights": "cpu-long", "weights_sha1": weights_digest("cpu-long"), **key}
    row.update(full_lower=0.5, full_upper=0.5, sub1024=0.6, sub2048=0.55, cpu_seconds=1.0)
    (tmp_path / "rows.jsonl").write_text(json.dumps(row) + "\n")
    copy = tmp_path / "copy.npz"
    copy.write_bytes(resolve_checkpoint("cpu-long").read_bytes())
    args = ["--out", str(tmp_path), "--weights", str(copy), "--report-only"]
    summary = cal.run(cal.build_args(args))
    assert summary["ned"]["n"] == 1
    assert "cpu-long weights" in (tmp_path / "table.md").read_text()


def test_unknown_weights_are_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cal.main(["--out", str(tmp_path), "--weights", "no-such-weights", "--report-only"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith("error: no checkpoint at no-such-weights")


def test_bad_arguments_are_one_line_errors():
    with pytest.raises(SystemExit):
        cal.build_args(["--models", "fc"])
    with pytest.raises(SystemExit):
        cal.build_args(["--per-category", "0"])


def test_report_only_rewrites_the_table_from_the_rows(tmp_path):
    key = {
        "weights": "cpu-long",
        "weights_sha1": weights_digest("cpu-long"),
        "inputs": "depth",
        "per_category": 8,
    }
    rows = [
        {
            **key,
            "model": "dpcg",
            "item": i,
            "full_lower": v,
            "full_upper": v,
            "sub1024": 2 * v,
            "sub2048": 1.5 * v,
            "cpu_seconds": 1.0,
        }
        for i, v in enumerate((0.3, 0.4, 0.5))
    ]
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = cal.run(cal.build_args(["--out", str(tmp_path), "--report-only"]))
    assert list(summary) == ["dpcg"] and summary["dpcg"]["ratio1024"] == pytest.approx(2.0)
    assert "| DPCG-Net | 3 |" in (tmp_path / "table.md").read_text()
