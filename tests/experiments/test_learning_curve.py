"""learning_curve: samples seen and wall time from a run's metrics log."""

import json

import pytest

from dpcgjax import config as C
from experiments import learning_curve
from experiments.learning_curve import curve


def test_curve_counts_samples_and_skips_pauses_between_runs(tmp_path):
    cfg = C.preset("cpu-long")[0]
    rows = [
        {"step": 10, "split": "train", "time": 1000.0},
        {"step": 20, "split": "train", "time": 1100.0},
        {"step": 20, "split": "val", "time": 1150.0, "emd_x10": 0.7, "cd_l1_x1e3": 20.0},
        {"step": 30, "split": "train", "time": 9000.0},  # resumed later: the gap is not wall time
        {"step": 40, "split": "train", "time": 9200.0},
        {"step": 40, "split": "val", "time": 9250.0, "emd_x10": 0.6, "cd_l1_x1e3": 18.0},
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = curve(tmp_path, cfg, start_samples=4000)
    assert [r["samples"] for r in out] == [4000 + 20 * 16, 4000 + 40 * 16]
    assert out[0]["wall_h"] == pytest.approx(100 / 3600)
    assert out[1]["wall_h"] == pytest.approx(300 / 3600)
    assert [r["emd_x10"] for r in out] == [0.7, 0.6]


def test_a_missing_run_folder_is_a_one_line_error(tmp_path, capsys):
    missing = tmp_path / "ed-none"
    with pytest.raises(SystemExit) as e:
        learning_curve.main(["--run", str(missing), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith("error: ") and str(missing / "config.json") in err
    assert not (tmp_path / "out").exists()
