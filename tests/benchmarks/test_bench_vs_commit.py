"""benchmarks.bench_vs_commit: its step timer runs in a tree of its own and reports the steps."""

import numpy as np
import pytest

from benchmarks import bench_vs_commit as bv
from dpcgjax import config as C


def _batches(path, steps, seed=0):
    cfg = C.preset("tiny")[0]
    rng = np.random.default_rng(seed)
    b = cfg.batch_size
    partial = rng.normal(size=(steps + 1, b, cfg.data.n_input, 3)).astype(np.float32)
    complete = rng.normal(size=(steps + 1, b, 4 * cfg.model.n_coarse, 3)).astype(np.float32)
    np.savez(path, partial=partial, complete=complete)


def test_child_times_the_steps_in_the_tree_it_is_given(tmp_path):
    _batches(tmp_path / "b.npz", steps=2)
    spec = {"label": "t", "preset": "tiny", "overrides": {"train_grid": 1}, "weights": None}
    out = bv.run_case(bv.REPO, spec, tmp_path / "b.npz")
    assert len(out["times"]) == 2 and all(t > 0 for t in out["times"])
    assert np.isfinite(out["loss"])
    bad = {**spec, "overrides": {"train_grid": 10**6}}
    with pytest.raises(RuntimeError, match="t failed: ValueError: train_grid must be in"):
        bv.run_case(bv.REPO, bad, tmp_path / "b.npz")


def test_report_gives_each_case_its_speed_up_and_mfu():
    res = {"commit": "abc", "rounds": 1, "steps": 2, "batch_size": 8, "n_input": 1024}
    res["peak_gflops"] = {"float32": 100.0, "bfloat16": 200.0}
    common = {"model_gflop": 1.0, "mfu_float32": 0.05, "mfu_bfloat16": 0.025}
    res["rows"] = [
        {"case": "abc", "step_s": 4.0, "samples_per_s": 2.0, "speedup": 1.0, "load_avg": [0.1]},
        {"case": "HEAD", "step_s": 2.0, "samples_per_s": 4.0, "speedup": 2.0, "load_avg": [1.2]},
    ]
    res["rows"] = [{**r, **common} for r in res["rows"]]
    text = bv.format_report(res)
    assert "| HEAD | 2.00 | 4.00 | 2.00x | 5.0 % | 2.5 % | 1.2 |" in text and "against abc" in text
    assert "100 and 200 GFLOP/s" in text


def test_a_preset_case_counts_the_folded_subset_only(monkeypatch):
    monkeypatch.setattr(bv, "worktree", lambda commit: bv.REPO)  # no checkout of the commit
    head, grid, fast = (spec for _, spec in bv.cases("abc", ["cpu-fast"])[1:])
    assert fast["label"] == "HEAD, cpu-fast" and fast["preset"] == "cpu-fast"
    full, sub = bv.step_flops(head, 8, 1024), bv.step_flops(grid, 8, 1024)
    assert bv.step_flops(fast, 8, 1024) == sub < full
