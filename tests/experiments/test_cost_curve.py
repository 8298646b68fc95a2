"""cost_curve: a lineage's validation error against the core-hours it took."""

import json

import pytest

from experiments import cost_curve as cc
from experiments.learning_curve import HEAD, table_row


def _lineage_md() -> str:
    """A lineage as experiments.learning_curve writes it: a first run, then one later stage."""
    start = {"samples": 4000, "emd_x10": 0.8, "cd_l1_x1e3": 24.0}
    own = [
        {"step": 250, "samples": 8000, "wall_h": 0.5, "emd_x10": 0.7, "cd_l1_x1e3": 20.0},
        {"step": 500, "samples": 12000, "wall_h": 1.0, "emd_x10": 0.65, "cd_l1_x1e3": 19.0},
    ]
    best = {"which": "best", "step": 300, "samples": 16800, "emd_x10": 0.6, "cd_l1_x1e3": 16.0}
    then = [
        {"step": 300, "samples": 16800, "wall_h": 0.75, "emd_x10": 0.61, "cd_l1_x1e3": 16.5},
        {"step": 400, "samples": 18400, "wall_h": 1.25, "emd_x10": 0.62, "cd_l1_x1e3": 16.6},
    ]
    lines = ["# Validation curve of `runs/a` (32 validation shapes, view 0)", "", *HEAD]
    lines += [table_row("shipped cpu", start), *(table_row("a", r) for r in own)]
    lines += ["", "## Then `runs/b`: from `runs/a`'s best", "", "On the validation items", ""]
    lines += [*HEAD, table_row("b best", best), table_row("b latest", {**best, "which": "latest"})]
    lines += ["", "Its own validation rows (32 shapes):", "", *HEAD]
    lines += [table_row("b", r) for r in then]
    return "\n".join(lines) + "\n"


def test_a_lineage_is_read_back_with_each_stage_at_the_wall_time_of_its_end():
    points = cc.lineage_points(_lineage_md())
    assert [p["samples"] for p in points] == [4000, 8000, 12000, 16800]
    # the start costs nothing; a later stage's best is drawn at its whole stage's wall time
    assert [p["wall_h"] for p in points] == [0.0, 0.5, 1.0, 2.25]
    assert [p["emd_x10"] for p in points] == [0.8, 0.7, 0.65, 0.6]
    assert points[-1]["cd_l1_x1e3"] == 16.0


def test_a_run_continues_the_lineage_and_its_unlogged_steps_are_estimated(tmp_path):
    run = tmp_path / "ed-next"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"batch_size": 16, "start_step": 100}))
    rows = [
        {"step": 110, "split": "train", "time": 0.0},
        {"step": 120, "split": "train", "time": 40.0},  # 4 s a step
        {"step": 130, "split": "train", "time": 100.0},  # 6 s a step
        {"step": 140, "split": "train", "time": 140.0},  # 4 s a step: median 4
        {"step": 140, "split": "val", "time": 150.0, "emd_x10": 0.5, "cd_l1_x1e3": 12.0},
        {"step": 150, "split": "train", "time": 5000.0},  # resumed much later: not wall time
        {"step": 160, "split": "train", "time": 5040.0},
        {"step": 160, "split": "val", "time": 5050.0, "emd_x10": 0.6, "cd_l1_x1e3": 13.0}
        | {"ema_emd_x10": 0.45, "ema_cd_l1_x1e3": 11.0},
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    begin = {"name": "end", "samples": 1000, "wall_h": 2.0, "emd_x10": 0.6, "cd_l1_x1e3": 14}
    points, gap = cc.run_points(run, begin, last_step=0)
    assert gap["steps"] == (0, 100) and gap["step_s"] == 4.0
    assert gap["wall_h"] == pytest.approx(100 * 4.0 / 3600)
    assert [p["samples"] for p in points] == [1000 + 140 * 16, 1000 + 160 * 16]
    assert points[0]["wall_h"] == pytest.approx(2.0 + (400 + 140) / 3600)
    assert points[1]["wall_h"] == pytest.approx(2.0 + (400 + 180) / 3600)
    # a checkpoint serves its EMA where the EMA scored the lower EMD
    assert (points[0]["emd_x10"], points[1]["emd_x10"]) == (0.5, 0.45)
    assert points[1]["cd_l1_x1e3"] == 11.0
    # a run that starts where the stage before it ended leaves no gap
    assert cc.run_points(run, begin, last_step=100)[1] is None


def test_the_command_draws_both_lineages_and_writes_their_tables(tmp_path):
    (tmp_path / "lineage.md").write_text(_lineage_md())
    run = tmp_path / "ed-next"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"batch_size": 16}))
    rows = [
        {"step": 10, "split": "train", "time": 0.0},
        {"step": 20, "split": "train", "time": 36.0},
        {"step": 20, "split": "val", "time": 40.0, "emd_x10": 0.55, "cd_l1_x1e3": 13.5},
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    argv = ["--lineage", str(tmp_path / "lineage.md"), "--run", str(run)]
    cc.main([*argv, "--out", str(tmp_path / "out")])
    assert (tmp_path / "out" / "learning_curve.png").stat().st_size > 0
    md = (tmp_path / "out" / "cost_curve.md").read_text()
    assert "| b best | 16800 | 4.50 | 0.6000 | 16.00 |" in md
    # 2.25 h of the lineage, then 36 s of this run, on 2 cores
    assert f"| ed-next step 20 | {16800 + 20 * 16} | {2 * (2.25 + 36 / 3600):.2f} |" in md
    assert "no log" not in md


def test_a_missing_lineage_is_a_one_line_error(tmp_path, capsys):
    missing = tmp_path / "no-such-lineage.md"
    with pytest.raises(SystemExit) as e:
        cc.main(["--lineage", str(missing), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith("error: ") and str(missing) in err
    assert not (tmp_path / "out").exists()
